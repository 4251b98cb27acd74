//! One step per RPC turns a proto request into checked domain types.
//!
//! Checks used to be spread over the service, the engine and the preprocessor: an image count was
//! checked three times on its way, Embed's text checks lived in the service and Similarity's in
//! the engine. Here each request is checked once, against the server's [`Limits`], before anything
//! is decoded, tokenized or queued, and becomes a `Valid*` value that only this module can build
//! (text-embeddings-inference's `ValidEncoding` is the model). The engine takes only those and
//! re-checks nothing. What needs an image's bytes (header, size, pixel format) is checked once by
//! [`crate::input::preprocess::Preprocessor::inspect`] on the blocking pool, the one place that reads
//! them; what needs the loaded head (its frame count) is checked where the head is resolved.

use crate::error::ServiceError;
use crate::input::preprocess::ImageData;
use crate::input::templates::Templates;
use crate::limits::Limits;
use crate::proto::{
    self, EmbedRequest, ScoreTrajectoryRequest, SimilarityRequest, TemplateSet, image::Data,
};
use crate::recipe::similarity::{DEFAULT_HIGH, DEFAULT_LOW};
use crate::recipe::trajectory::FrameCount;

/// Longest text accepted, in bytes (CLIP sees at most 77 tokens of it anyway).
pub(crate) const MAX_TEXT_BYTES: usize = 16 * 1024;

/// Most frames a request may ask to sample from one trajectory.
pub(crate) const MAX_SAMPLED_FRAMES: usize = 1024;

/// What a request is checked against: the server's limits (its flags) and the model's
/// embedding size, which a client's goal vector must have.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Bounds {
    /// The server's limits.
    pub(crate) limits: Limits,
    /// The model's embedding size.
    pub(crate) embedding_dim: usize,
}

/// Proof that a value came out of this module's checks; nothing else can make one.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Checked(());

/// A checked Embed request: images and texts within their limits, at least one of them.
#[derive(Debug, Clone)]
pub(crate) struct ValidEmbed {
    /// The images, each carrying data, at most `max_images`.
    pub images: Vec<ImageData>,
    /// The texts, each non-empty and short enough, at most `max_texts`.
    pub texts: Vec<String>,
    /// Sealed: built only by [`embed`].
    _sealed: Checked,
}

/// What the images of a Similarity request are scored against.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Goal {
    /// One goal text for every image (`text`).
    Shared(String),
    /// One goal text per image, in image order (`texts`).
    PerImage(Vec<String>),
    /// A learned prompt by name (`prompt`), for every image.
    Prompt(String),
    /// A goal vector, L2-normalised and of the model's size (`goal_embedding`), for every image.
    Embedding(Vec<f32>),
}

/// The similarity range mapped onto rewards -1 to 0, checked usable in f32.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Scale {
    /// Similarity mapped to reward -1.
    pub low: f32,
    /// Similarity mapped to reward 0.
    pub high: f32,
}

/// The VLM-RM goal-baseline option.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Baseline {
    /// The baseline text.
    pub text: String,
    /// Projection strength in [0, 1].
    pub alpha: f32,
}

/// A checked Similarity request.
#[derive(Debug, Clone)]
pub(crate) struct ValidSimilarity {
    /// The frames to score, at least one, at most `max_images`.
    pub images: Vec<ImageData>,
    /// The goal text(s); per-image goals number exactly as many as the images.
    pub goal: Goal,
    /// How each goal becomes prompts, within the template limits.
    pub templates: Templates,
    /// The reward scaling.
    pub scale: Scale,
    /// The goal-baseline option.
    pub baseline: Option<Baseline>,
    /// Sealed: built only by [`similarity`].
    _sealed: Checked,
}

/// One trajectory of a ScoreTrajectory request.
#[derive(Debug, Clone)]
pub(crate) struct Trajectory {
    /// Its frames in time order, at least one.
    pub frames: Vec<ImageData>,
    /// Its instruction, non-empty and short enough.
    pub instruction: String,
}

/// A checked ScoreTrajectory request.
#[derive(Debug, Clone)]
pub(crate) struct ValidTrajectories {
    /// At least one trajectory.
    pub trajectories: Vec<Trajectory>,
    /// The head's name; empty picks the only head.
    pub head: String,
    /// Frames to sample from each.
    pub frames: FrameCount,
    /// Sealed: built only by [`score_trajectory`].
    _sealed: Checked,
}

/// Checks an Embed request.
pub(crate) fn embed(req: EmbedRequest, bounds: &Bounds) -> Result<ValidEmbed, ServiceError> {
    if req.images.is_empty() && req.texts.is_empty() {
        return Err(ServiceError::invalid(
            "request is empty: send images, texts or both",
        ));
    }
    count(
        "texts",
        req.texts.len(),
        bounds.limits.max_texts_per_request,
        "--max-texts-per-request",
    )?;
    for (i, t) in req.texts.iter().enumerate() {
        text(&format!("texts[{i}]"), t)?;
    }
    Ok(ValidEmbed {
        images: images("images", req.images, bounds)?,
        texts: req.texts,
        _sealed: Checked(()),
    })
}

/// Checks a Similarity request.
pub(crate) fn similarity(
    req: SimilarityRequest,
    bounds: &Bounds,
) -> Result<ValidSimilarity, ServiceError> {
    let templates = templates(req.templates, req.custom_templates, bounds)?;
    if req.baseline.is_empty() && req.alpha != 0.0 {
        return Err(ServiceError::invalid("alpha is set but baseline is empty"));
    }
    let set: Vec<&str> = [
        (!req.text.is_empty(), "text"),
        (!req.texts.is_empty(), "texts"),
        (!req.prompt.is_empty(), "prompt"),
        (req.goal_embedding.is_some(), "goal_embedding"),
    ]
    .into_iter()
    .filter_map(|(set, name)| set.then_some(name))
    .collect();
    if set.len() > 1 {
        return Err(ServiceError::invalid(format!(
            "{} are {} set: set exactly one of text (one goal for every image), texts (one per image), prompt (a learned prompt) and goal_embedding (a goal vector)",
            set.join(" and "),
            if set.len() == 2 { "both" } else { "all" }
        )));
    }
    let goal = match set.first().copied() {
        Some("texts") => {
            if req.texts.len() != req.images.len() {
                return Err(ServiceError::invalid(format!(
                    "texts has {} items but images has {}: send one text per image, or one `text` for all",
                    req.texts.len(),
                    req.images.len()
                )));
            }
            for (i, t) in req.texts.iter().enumerate() {
                text(&format!("texts[{i}]"), t)?;
            }
            Goal::PerImage(req.texts)
        }
        Some("prompt") => Goal::Prompt(req.prompt),
        Some("goal_embedding") => Goal::Embedding(goal_vector(
            req.goal_embedding.map(|e| e.values).unwrap_or_default(),
            bounds.embedding_dim,
        )?),
        _ => {
            text("text", &req.text)?;
            Goal::Shared(req.text)
        }
    };
    let scale = scale(
        req.low.unwrap_or(DEFAULT_LOW),
        req.high.unwrap_or(DEFAULT_HIGH),
    )?;
    let baseline = if req.baseline.is_empty() {
        None
    } else {
        text("baseline", &req.baseline)?;
        if !(0.0..=1.0).contains(&req.alpha) {
            return Err(ServiceError::invalid(format!(
                "alpha ({}) must be in [0, 1]",
                req.alpha
            )));
        }
        Some(Baseline {
            text: req.baseline,
            alpha: req.alpha,
        })
    };
    if req.images.is_empty() {
        return Err(ServiceError::invalid(
            "images is empty: send at least one image",
        ));
    }
    Ok(ValidSimilarity {
        images: images("images", req.images, bounds)?,
        goal,
        templates,
        scale,
        baseline,
        _sealed: Checked(()),
    })
}

/// Checks a ScoreTrajectory request (the sampled-frame total is checked once the head is known).
pub(crate) fn score_trajectory(
    req: ScoreTrajectoryRequest,
) -> Result<ValidTrajectories, ServiceError> {
    if req.trajectories.is_empty() {
        return Err(ServiceError::invalid(
            "trajectories is empty: send at least one trajectory",
        ));
    }
    let frames = match req.num_frames {
        None => FrameCount::HeadDefault,
        Some(0) => FrameCount::All,
        Some(n) if n as usize > MAX_SAMPLED_FRAMES => {
            return Err(ServiceError::invalid(format!(
                "num_frames is {n}, more than the limit of {MAX_SAMPLED_FRAMES}"
            )));
        }
        Some(n) => FrameCount::Uniform(n as usize),
    };
    let trajectories = req
        .trajectories
        .into_iter()
        .enumerate()
        .map(|(t, traj)| {
            if traj.frames.is_empty() {
                return Err(ServiceError::invalid(format!(
                    "trajectories[{t}].frames is empty: send at least one frame"
                )));
            }
            text(&format!("trajectories[{t}].instruction"), &traj.instruction)?;
            Ok(Trajectory {
                frames: image_data(traj.frames, &format!("trajectories[{t}].frames"))?,
                instruction: traj.instruction,
            })
        })
        .collect::<Result<Vec<_>, ServiceError>>()?;
    Ok(ValidTrajectories {
        trajectories,
        head: req.head,
        frames,
        _sealed: Checked(()),
    })
}

/// Checks one text field: present, not too long (UTF-8 is the type's guarantee).
fn text(field: &str, text: &str) -> Result<(), ServiceError> {
    if text.trim().is_empty() {
        return Err(ServiceError::invalid(format!("{field} is empty")));
    }
    if text.len() > MAX_TEXT_BYTES {
        return Err(ServiceError::invalid(format!(
            "{field} is {} bytes, more than the limit of {MAX_TEXT_BYTES}",
            text.len()
        )));
    }
    Ok(())
}

fn count(field: &str, n: usize, limit: usize, flag: &'static str) -> Result<(), ServiceError> {
    if n > limit {
        let reason = match field {
            "images" => "TOO_MANY_IMAGES",
            "texts" => "TOO_MANY_TEXTS",
            _ => "TOO_MANY_ITEMS",
        };
        return Err(ServiceError::invalid_field(
            reason,
            Some(field.to_string()),
            format!("{field} has {n} items, more than the limit of {limit} per request ({flag})"),
        )
        .with_metadata(&[("flag", flag.to_string()), ("limit", limit.to_string())]));
    }
    Ok(())
}

/// A request's image list: within the count limit, each carrying data.
fn images(
    field: &str,
    images: Vec<proto::Image>,
    bounds: &Bounds,
) -> Result<Vec<ImageData>, ServiceError> {
    count(
        field,
        images.len(),
        bounds.limits.max_images_per_request,
        "--max-images-per-request",
    )?;
    image_data(images, field)
}

/// Proto images as image data, naming the first one that carries none.
fn image_data(images: Vec<proto::Image>, field: &str) -> Result<Vec<ImageData>, ServiceError> {
    images
        .into_iter()
        .enumerate()
        .map(|(i, image)| match image.data {
            Some(Data::Encoded(bytes)) => Ok(ImageData::Encoded(bytes)),
            Some(Data::Raw(raw)) => Ok(ImageData::Raw {
                width: raw.width,
                height: raw.height,
                rgb: raw.rgb,
            }),
            None => Err(ServiceError::invalid(format!(
                "{field}[{i}] has no data: set `encoded` (PNG/JPEG bytes) or `raw` (RGB pixels)"
            ))),
        })
        .collect()
}

fn templates(set: i32, custom: Vec<String>, bounds: &Bounds) -> Result<Templates, ServiceError> {
    let set = TemplateSet::try_from(set)
        .map_err(|_| ServiceError::invalid(format!("templates has unknown value {set}")))?;
    if set != TemplateSet::Custom && !custom.is_empty() {
        return Err(ServiceError::invalid(
            "custom_templates is set but templates is not TEMPLATE_SET_CUSTOM",
        ));
    }
    Ok(match set {
        TemplateSet::None => Templates::None,
        TemplateSet::Photo => Templates::Photo,
        TemplateSet::Imagenet80 => Templates::ImageNet80,
        TemplateSet::Custom => {
            let (most, bytes) = (
                bounds.limits.max_templates,
                bounds.limits.max_template_bytes,
            );
            if custom.len() > most {
                return Err(ServiceError::invalid(format!(
                    "custom_templates has {} items, more than the limit of {most} (--max-templates)",
                    custom.len()
                )));
            }
            if let Some((i, t)) = custom.iter().enumerate().find(|(_, t)| t.len() > bytes) {
                return Err(ServiceError::invalid(format!(
                    "custom_templates[{i}] is {} bytes, more than the limit of {bytes} (--max-template-bytes)",
                    t.len()
                )));
            }
            Templates::custom(custom)?
        }
    })
}

/// A client's goal vector: the model's size, finite, not zero; returned L2-normalised.
fn goal_vector(mut values: Vec<f32>, dim: usize) -> Result<Vec<f32>, ServiceError> {
    if values.len() != dim {
        return Err(ServiceError::invalid(format!(
            "goal_embedding has {} values but this model's embeddings have {dim}",
            values.len()
        )));
    }
    if let Some(i) = values.iter().position(|x| !x.is_finite()) {
        return Err(ServiceError::invalid(format!(
            "goal_embedding[{i}] is {}: every value must be finite",
            values[i]
        )));
    }
    let norm = values.iter().map(|x| x * x).sum::<f32>().sqrt();
    if norm == 0.0 || !norm.is_finite() {
        return Err(ServiceError::invalid(
            "goal_embedding is all zeros (or its norm overflows f32): it has no direction",
        ));
    }
    values.iter_mut().for_each(|x| *x /= norm);
    Ok(values)
}

/// Checks the reward scaling: finite, ordered, and with 1 / (high - low) finite in f32.
fn scale(low: f32, high: f32) -> Result<Scale, ServiceError> {
    if !(low.is_finite() && high.is_finite() && high > low) {
        return Err(ServiceError::invalid(format!(
            "low ({low}) must be below high ({high}) and both finite"
        )));
    }
    if !(1.0 / (high - low)).is_finite() {
        return Err(ServiceError::invalid(format!(
            "low ({low}) and high ({high}) are too close: 1 / (high - low) overflows f32"
        )));
    }
    Ok(Scale { low, high })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::proto::{Image, RawImage};

    fn bounds() -> Bounds {
        Bounds {
            limits: Limits {
                max_images_per_request: 4,
                max_texts_per_request: 2,
                max_templates: 2,
                max_template_bytes: 16,
                ..Limits::default()
            },
            embedding_dim: 3,
        }
    }

    fn image() -> Image {
        Image {
            data: Some(Data::Raw(RawImage {
                width: 1,
                height: 1,
                rgb: vec![0, 0, 0],
            })),
        }
    }

    fn request(images: usize) -> SimilarityRequest {
        SimilarityRequest {
            images: vec![image(); images],
            text: "a red snake".into(),
            ..Default::default()
        }
    }

    fn refused(r: Result<impl std::fmt::Debug, ServiceError>) -> String {
        match r {
            Err(ServiceError::InvalidArgument { message, .. }) => message,
            other => panic!("expected INVALID_ARGUMENT, got {other:?}"),
        }
    }

    #[test]
    fn a_goal_is_one_text_or_one_text_per_image() {
        let shared = similarity(request(2), &bounds()).unwrap();
        assert_eq!(shared.goal, Goal::Shared("a red snake".into()));
        let mut per_image = request(2);
        per_image.text.clear();
        per_image.texts = vec!["a red snake".into(), "a blue snake".into()];
        let v = similarity(per_image.clone(), &bounds()).unwrap();
        assert_eq!(
            v.goal,
            Goal::PerImage(vec!["a red snake".into(), "a blue snake".into()])
        );

        let mut both = per_image.clone();
        both.text = "a red snake".into();
        assert!(refused(similarity(both, &bounds())).contains("text and texts are both set"));
        let mut short = per_image.clone();
        short.texts.pop();
        assert!(
            refused(similarity(short, &bounds())).contains("texts has 1 items but images has 2")
        );
        let mut blank = per_image;
        blank.texts[1] = " ".into();
        assert_eq!(refused(similarity(blank, &bounds())), "texts[1] is empty");
        let mut none = request(1);
        none.text.clear();
        assert_eq!(refused(similarity(none, &bounds())), "text is empty");
    }

    #[test]
    fn a_goal_vector_is_checked_and_normalised_and_exclusive() {
        let with = |values: Vec<f32>| SimilarityRequest {
            images: vec![image()],
            goal_embedding: Some(proto::Embedding { values }),
            ..Default::default()
        };
        let v = similarity(with(vec![0.0, 3.0, 4.0]), &bounds()).unwrap();
        assert_eq!(v.goal, Goal::Embedding(vec![0.0, 0.6, 0.8]));
        assert!(refused(similarity(with(vec![1.0; 4]), &bounds())).contains("has 4 values"));
        assert!(refused(similarity(with(vec![0.0; 3]), &bounds())).contains("all zeros"));
        let nan = refused(similarity(with(vec![1.0, f32::NAN, 0.0]), &bounds()));
        assert!(nan.contains("goal_embedding[1]"), "{nan}");
        let mut two = with(vec![1.0, 0.0, 0.0]);
        two.prompt = "red_W".into();
        let e = refused(similarity(two, &bounds()));
        assert!(e.contains("prompt and goal_embedding are both set"), "{e}");
        let mut prompt = request(1);
        prompt.text.clear();
        prompt.prompt = "red_W".into();
        assert_eq!(
            similarity(prompt, &bounds()).unwrap().goal,
            Goal::Prompt("red_W".into())
        );
    }

    #[test]
    fn every_limit_is_named_with_its_flag() {
        assert!(refused(similarity(request(5), &bounds())).contains("--max-images-per-request"));
        assert!(refused(similarity(request(0), &bounds())).contains("images is empty"));
        let texts = EmbedRequest {
            images: vec![],
            texts: vec!["a".into(); 3],
        };
        assert!(refused(embed(texts, &bounds())).contains("--max-texts-per-request"));
        let mut custom = request(1);
        custom.templates = TemplateSet::Custom as i32;
        custom.custom_templates = vec!["{}".into(); 3];
        assert!(refused(similarity(custom.clone(), &bounds())).contains("--max-templates"));
        custom.custom_templates = vec!["a photo of {} in the dark".into()];
        assert!(refused(similarity(custom, &bounds())).contains("--max-template-bytes"));
        let mut tight = request(1);
        (tight.low, tight.high) = (Some(0.3), Some(0.3));
        assert!(refused(similarity(tight, &bounds())).contains("must be below high"));
        let mut alpha = request(1);
        alpha.alpha = 0.5;
        assert!(refused(similarity(alpha, &bounds())).contains("baseline is empty"));
    }

    #[test]
    fn num_frames_unset_zero_and_n_mean_three_things() {
        let req = |n: Option<u32>| ScoreTrajectoryRequest {
            trajectories: vec![proto::Trajectory {
                frames: vec![image()],
                instruction: "pick up the cup".into(),
            }],
            head: String::new(),
            num_frames: n,
        };
        let frames = |n| score_trajectory(req(n)).unwrap().frames;
        assert_eq!(frames(None), FrameCount::HeadDefault);
        assert_eq!(frames(Some(0)), FrameCount::All);
        assert_eq!(frames(Some(8)), FrameCount::Uniform(8));
        assert!(refused(score_trajectory(req(Some(5000)))).contains("limit of 1024"));
        let mut empty = req(None);
        empty.trajectories[0].frames.clear();
        assert!(refused(score_trajectory(empty)).contains("trajectories[0].frames is empty"));
    }
}
