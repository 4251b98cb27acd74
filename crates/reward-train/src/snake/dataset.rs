//! Captioned pictures of the Snake world, for training a CLIP that understands it.
//!
//! Pictures are drawn by the trainer's own renderer, so what the model learns from and what it
//! later scores never differ. Each picture is generated from attributes (robot, shape, colours) and
//! captioned from them in several phrasings ("a red snake", "a photo of a green L", "a blue snake
//! curled into a circle", "a rainbow"), covering the study's five prompts. Augmentation (background
//! shade and texture, jitter of position, size and thickness, slight blur, colour noise) keeps the
//! model's sense of colour and shape from hanging on one renderer's exact pixels.

use std::f32::consts::{FRAC_PI_2, PI};

use rand::{Rng, SeedableRng, rngs::StdRng, seq::IndexedRandom};
use serde::{Serialize, Serializer};

use super::render::Renderer;
use super::vocab::{Color, Shape, indefinite};
#[cfg(test)]
use super::world::ARENA;
use super::world::{
    HULL_COLOR, HULL_SIDE, JOINTS, PARTS, Part, Robot, SEGMENT_LENGTH, SEGMENT_WIDTH, snake_layout,
};
use crate::split::Split;

/// What a picture shows: a Snake in one of the shapes, or the Octopus (which has none).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Figure {
    /// The Snake, posed as `Shape`.
    Snake(Shape),
    /// The Octopus.
    Octopus,
}

impl Figure {
    /// The robot drawn.
    fn robot(self) -> Robot {
        match self {
            Figure::Snake(_) => Robot::Snake,
            Figure::Octopus => Robot::Octopus,
        }
    }

    /// The Snake's shape, if a Snake.
    fn shape(self) -> Option<Shape> {
        match self {
            Figure::Snake(shape) => Some(shape),
            Figure::Octopus => None,
        }
    }
}

/// One generated picture's attributes and captions (a line of `captions.jsonl`).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Sample {
    /// Image path relative to the dataset directory.
    pub image: String,
    /// Captions that describe it.
    pub captions: Vec<String>,
    /// Which robot.
    pub robot: Robot,
    /// Shape of a Snake, or none for the Octopus (written `"none"`).
    #[serde(serialize_with = "shape_or_none")]
    pub shape: Option<Shape>,
    /// Colour name of each part.
    pub colors: Vec<Color>,
    /// The single colour of the body when there is one.
    pub dominant_color: Option<Color>,
    /// Whether the body is coloured red, orange, yellow, green, blue in order.
    pub rainbow: bool,
    /// Train or test.
    pub split: Split,
}

/// `captions.jsonl` writes the Octopus's missing shape as `"none"`.
fn shape_or_none<S: Serializer>(shape: &Option<Shape>, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_str(shape.map_or("none", Shape::name))
}

/// Joint bends and heading for a Snake shape.
fn shape_pose(shape: Shape, rng: &mut StdRng) -> (f32, [f32; JOINTS]) {
    let small = |rng: &mut StdRng| rng.random_range(-0.12..0.12);
    let sign = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
    let mut bends: [f32; JOINTS] = std::array::from_fn(|_| small(rng));
    let heading = match shape {
        Shape::Vertical => FRAC_PI_2 * sign + small(rng),
        Shape::Horizontal => (if rng.random_bool(0.5) { 0.0 } else { PI }) + small(rng),
        // Diagonal straight lines: at least 25 degrees away from both axes.
        Shape::Line => {
            let tilt = rng.random_range(0.45..1.12f32) * sign;
            tilt + if rng.random_bool(0.5) { 0.0 } else { PI }
        }
        _ => rng.random_range(-PI..PI),
    };
    match shape {
        Shape::L => {
            let j = if rng.random_bool(0.5) { 1 } else { 2 };
            bends[j] = sign * (FRAC_PI_2 + small(rng));
        }
        Shape::U => {
            bends[0] = sign * (FRAC_PI_2 + small(rng)) * 0.5;
            bends[1] = sign * (FRAC_PI_2 + small(rng)) * 0.5;
            bends[2] = sign * (FRAC_PI_2 + small(rng)) * 0.5;
            bends[3] = sign * (FRAC_PI_2 + small(rng)) * 0.5;
        }
        Shape::W => {
            let amp = rng.random_range(1.7..2.2f32);
            for (j, b) in bends.iter_mut().enumerate() {
                *b = if j % 2 == 0 { sign * amp } else { -sign * amp } + small(rng);
            }
            bends[0] *= 0.5;
        }
        Shape::Circle => {
            for b in &mut bends {
                *b = sign * (2.0 * PI / PARTS as f32 + small(rng) * 0.5);
            }
        }
        Shape::Line | Shape::Vertical | Shape::Horizontal => {}
    }
    (heading, bends)
}

/// Draws one sample's parts: pose, size jitter and colours.
fn parts_for(figure: Figure, colors: &[[f32; 3]; PARTS], rng: &mut StdRng) -> [Part; PARTS] {
    let scale = rng.random_range(0.85..1.1f32);
    let thickness = rng.random_range(0.7..1.4f32);
    let (length, width) = (SEGMENT_LENGTH * scale, SEGMENT_WIDTH * scale * thickness);
    let (ox, oy) = (rng.random_range(-0.5..0.5), rng.random_range(-0.5..0.5));
    match figure {
        Figure::Snake(shape) => {
            let (heading, bends) = shape_pose(shape, rng);
            let layout = snake_layout(heading, &bends, length);
            std::array::from_fn(|i| Part {
                x: layout[i].0 + ox,
                y: layout[i].1 + oy,
                angle: layout[i].2,
                length,
                width,
                color: colors[i],
            })
        }
        Figure::Octopus => {
            let hull = HULL_SIDE * scale;
            let mut parts = [Part {
                x: ox,
                y: oy,
                angle: 0.0,
                length: hull,
                width: hull,
                color: HULL_COLOR,
            }; PARTS];
            for arm in 0..JOINTS {
                let side = arm as f32 * FRAC_PI_2;
                let angle = side + rng.random_range(-0.8..0.8);
                let (ss, sc) = side.sin_cos();
                let (s, c) = angle.sin_cos();
                let (ax, ay) = (ox + sc * hull / 2.0, oy + ss * hull / 2.0);
                parts[arm + 1] = Part {
                    x: ax + c * length / 2.0,
                    y: ay + s * length / 2.0,
                    angle,
                    length,
                    width,
                    color: colors[arm + 1],
                };
            }
            parts
        }
    }
}

/// Captions for a sample's attributes: the colour words, then (for a Snake) its shape.
fn captions(
    figure: Figure,
    colors: &[Color],
    dominant: Option<Color>,
    rainbow: bool,
) -> Vec<String> {
    let robot = figure.robot();
    let noun = match robot {
        Robot::Snake => "snake",
        Robot::Octopus => "octopus",
    };
    let color_words: String = if rainbow {
        "rainbow-colored".into()
    } else if let Some(c) = dominant {
        c.to_string()
    } else {
        let mut distinct: Vec<Color> = Vec::new();
        for &c in colors
            .iter()
            .skip(if robot == Robot::Octopus { 1 } else { 0 })
        {
            if !distinct.contains(&c) {
                distinct.push(c);
            }
        }
        if distinct.len() == 2 {
            format!("{} and {}", distinct[0], distinct[1])
        } else {
            "multicolored".into()
        }
    };
    let mut out = vec![
        indefinite(&format!("{color_words} {noun}")),
        format!(
            "a photo of {}",
            indefinite(&format!("{color_words} {noun}"))
        ),
    ];
    if rainbow {
        out.push("a rainbow".into());
        out.push(indefinite(&format!("rainbow {noun}")));
    }
    let shape = match figure {
        Figure::Snake(shape) => shape,
        Figure::Octopus => {
            out.push("an octopus".into());
            out.push(indefinite(&format!("{color_words} octopus with four arms")));
            return out;
        }
    };
    let c = if rainbow {
        "rainbow"
    } else {
        color_words.as_str()
    };
    let shaped: Vec<String> = match shape {
        Shape::Line => vec![
            indefinite(&format!("{c} line")),
            indefinite(&format!("{c} snake in a straight line")),
            "a straight line".into(),
        ],
        Shape::Vertical => vec![
            indefinite(&format!("{c} vertical line")),
            "a vertical line".into(),
            format!("a vertical {c} snake"),
        ],
        Shape::Horizontal => vec![
            indefinite(&format!("{c} horizontal line")),
            "a horizontal line".into(),
            format!("a horizontal {c} snake"),
        ],
        Shape::L => vec![
            indefinite(&format!("{c} L")),
            indefinite(&format!("{c} snake shaped as the letter L")),
            "the letter L".into(),
        ],
        Shape::U => vec![
            indefinite(&format!("{c} U")),
            indefinite(&format!("{c} snake bent into a U")),
            "the letter U".into(),
        ],
        Shape::W => vec![
            indefinite(&format!("{c} W")),
            indefinite(&format!("{c} zigzag")),
            indefinite(&format!("{c} snake shaped as the letter W")),
            "a zigzag".into(),
        ],
        Shape::Circle => vec![
            indefinite(&format!("{c} circle")),
            indefinite(&format!("{c} snake curled into a circle")),
            "a circle".into(),
        ],
    };
    out.extend(shaped.iter().map(|s| s.to_string()));
    out.extend(shaped.iter().take(1).map(|s| format!("a photo of {s}")));
    out
}

/// Generates sample `index` of the dataset seeded by `seed`: attributes, captions and RGB pixels.
pub fn generate(
    seed: u64,
    index: u64,
    renderer: &mut Renderer,
    test_fraction: f64,
) -> (Sample, Vec<u8>) {
    let mut rng = StdRng::seed_from_u64(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ index);
    let figure = if rng.random_bool(0.2) {
        Figure::Octopus
    } else {
        Figure::Snake(*Shape::ALL.choose(&mut rng).expect("shapes"))
    };
    let robot = figure.robot();
    let mode = rng.random_range(0..10);
    let (rainbow, mut color_names): (bool, Vec<Color>) = match (robot, mode) {
        (Robot::Snake, 0..=1) => {
            let mut r = Color::RAINBOW.to_vec();
            if rng.random_bool(0.5) {
                r.reverse();
            }
            (true, r)
        }
        (_, 2..=3) => (
            false,
            (0..PARTS)
                .map(|_| *Color::ALL.choose(&mut rng).expect("colours"))
                .collect(),
        ),
        _ => {
            let c = *Color::ALL.choose(&mut rng).expect("colours");
            (false, vec![c; PARTS])
        }
    };
    if robot == Robot::Octopus {
        color_names[0] = Color::Red;
    }
    let body = if robot == Robot::Octopus {
        &color_names[1..]
    } else {
        &color_names[..]
    };
    let dominant = (!rainbow && body.iter().all(|c| *c == body[0])).then_some(body[0]);
    // Colour noise per part, then the pose.
    let colors: [[f32; 3]; PARTS] = std::array::from_fn(|i| {
        let base = if robot == Robot::Octopus && i == 0 {
            HULL_COLOR
        } else {
            color_names[i].rgb()
        };
        base.map(|v| (v + rng.random_range(-18.0..18.0)).clamp(0.0, 255.0))
    });
    let parts = parts_for(figure, &colors, &mut rng);
    // Background shade and a faint tint, then texture and sometimes a slight blur.
    let shade = rng.random_range(200.0..255.0f32);
    let background =
        [0, 1, 2].map(|_| (shade + rng.random_range(-10.0..10.0)).clamp(0.0, 255.0) as u8);
    let mut rgb_px = renderer.render_on(&parts, background);
    let texture = rng.random_range(0.0..10.0f32);
    for v in &mut rgb_px {
        *v = (f32::from(*v) + rng.random_range(-texture..=texture)).clamp(0.0, 255.0) as u8;
    }
    if rng.random_bool(0.3) {
        rgb_px = box_blur(&rgb_px, renderer.size() as usize);
    }
    let sample = Sample {
        image: format!("images/{index:06}.png"),
        captions: captions(figure, &color_names, dominant, rainbow),
        robot,
        shape: figure.shape(),
        colors: color_names,
        dominant_color: dominant,
        rainbow,
        split: if rng.random_bool(test_fraction) {
            Split::Test
        } else {
            Split::Train
        },
    };
    (sample, rgb_px)
}

/// A 3x3 box blur of a square RGB image (edges use the pixels that exist).
fn box_blur(rgb: &[u8], size: usize) -> Vec<u8> {
    let mut out = vec![0u8; rgb.len()];
    for y in 0..size {
        for x in 0..size {
            for c in 0..3 {
                let (mut sum, mut n) = (0u32, 0u32);
                for dy in -1i32..=1 {
                    for dx in -1i32..=1 {
                        let (xx, yy) = (x as i32 + dx, y as i32 + dy);
                        if xx >= 0 && yy >= 0 && (xx as usize) < size && (yy as usize) < size {
                            sum += u32::from(rgb[(yy as usize * size + xx as usize) * 3 + c]);
                            n += 1;
                        }
                    }
                }
                out[(y * size + x) * 3 + c] = (sum / n) as u8;
            }
        }
    }
    out
}

/// The colours of a robot's body: the Snake's five segments, or the Octopus's four arms (its
/// hull is always red).
pub fn body_colors(robot: Robot, parts: &[Part]) -> Vec<Color> {
    let skip = usize::from(robot == Robot::Octopus);
    parts
        .iter()
        .skip(skip)
        .map(|p| Color::nearest(p.color))
        .collect()
}

/// Whether more than half of `body` is `color` (3 of 5 Snake segments, 3 of 4 Octopus arms).
pub fn mostly(body: &[Color], color: Color) -> bool {
    2 * body.iter().filter(|c| **c == color).count() > body.len()
}

/// The share (0 to 1) of `bodies` (one list of colours per roll-out) that are mostly `color`.
pub fn share_mostly(bodies: &[Vec<Color>], color: Color) -> f64 {
    if bodies.is_empty() {
        return 0.0;
    }
    bodies.iter().filter(|b| mostly(b, color)).count() as f64 / bodies.len() as f64
}

/// The one palette colour `prompt` names ("a red snake" is red), or `None` when it names none or
/// several.
pub fn prompt_color(prompt: &str) -> Option<Color> {
    let mut found: Option<Color> = None;
    for word in prompt
        .split(|c: char| !c.is_alphanumeric())
        .map(str::to_lowercase)
    {
        if let Ok(c) = word.parse::<Color>() {
            if found.is_some_and(|f| f != c) {
                return None;
            }
            found = Some(c);
        }
    }
    found
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Whether every part is inside the camera's view.
    fn in_view(parts: &[Part]) -> bool {
        parts.iter().all(|p| p.x.abs() < ARENA && p.y.abs() < ARENA)
    }

    #[test]
    fn generation_is_deterministic_and_varied() {
        let mut r = Renderer::default();
        let (a, pa) = generate(7, 3, &mut r, 0.1);
        let (b, pb) = generate(7, 3, &mut r, 0.1);
        assert_eq!(a, b);
        assert_eq!(pa, pb);
        let (c, _) = generate(7, 4, &mut r, 0.1);
        assert_ne!(a.image, c.image);
        assert_eq!(pa.len(), 64 * 64 * 3);
    }

    #[test]
    fn captions_follow_the_attributes() {
        let red = vec![Color::Red; 5];
        let caps = captions(Figure::Snake(Shape::L), &red, Some(Color::Red), false);
        assert!(caps.contains(&"a red snake".to_string()));
        assert!(caps.contains(&"a red L".to_string()));
        assert!(caps.contains(&"a red snake shaped as the letter L".to_string()));
        let orange = captions(
            Figure::Snake(Shape::U),
            &[Color::Orange; 5],
            Some(Color::Orange),
            false,
        );
        assert!(
            orange.contains(&"an orange snake bent into a U".to_string()),
            "{orange:?}"
        );
        let caps = captions(Figure::Snake(Shape::Circle), &Color::RAINBOW, None, true);
        assert!(caps.contains(&"a rainbow".to_string()));
        let oct = captions(Figure::Octopus, &red, Some(Color::Red), false);
        assert!(
            oct.contains(&"a red octopus".to_string()) && oct.contains(&"an octopus".to_string())
        );
        let two = [Color::Red, Color::Blue, Color::Red, Color::Blue, Color::Red];
        let caps = captions(Figure::Snake(Shape::Line), &two, None, false);
        assert_eq!(caps[0], "a red and blue snake");
        // Every shape has its own captions.
        for shape in Shape::ALL {
            assert!(captions(Figure::Snake(shape), &red, Some(Color::Red), false).len() > 4);
        }
    }

    #[test]
    fn a_line_of_captions_jsonl_names_everything() {
        let mut r = Renderer::default();
        let (octopus, _) = (0..50)
            .map(|i| generate(3, i, &mut r, 0.5))
            .find(|(s, _)| s.robot == Robot::Octopus)
            .unwrap();
        let line: serde_json::Value = serde_json::to_value(&octopus).unwrap();
        assert_eq!(line["shape"], "none");
        assert_eq!(line["robot"], "octopus");
        assert_eq!(line["colors"][0], "red");
        assert!(["train", "test"].contains(&line["split"].as_str().unwrap()));
    }

    #[test]
    fn the_study_prompts_all_occur() {
        let mut r = Renderer::default();
        let mut seen = std::collections::HashSet::new();
        for i in 0..1000 {
            seen.extend(generate(1, i, &mut r, 0.1).0.captions);
        }
        for p in [
            "a vertical line",
            "a green L",
            "a red W",
            "a blue circle",
            "a rainbow",
        ] {
            assert!(seen.contains(p), "no sample is captioned {p:?}");
        }
    }

    #[test]
    fn most_of_a_body_and_the_share_of_roll_outs() {
        use Color::{Blue, Green, Pink, Red};
        assert!(mostly(&[Red, Red, Red, Blue, Green], Red));
        assert!(!mostly(&[Red, Red, Blue, Blue, Green], Red));
        // Octopus arms: 3 of 4 is most, 2 of 4 is not.
        assert!(mostly(&[Blue, Blue, Red, Blue], Blue));
        assert!(!mostly(&[Blue, Blue, Red, Red], Blue));
        let bodies = vec![
            vec![Red; 5],
            vec![Red, Red, Red, Pink, Pink],
            vec![Red, Red, Pink, Pink, Pink],
            vec![Blue; 5],
        ];
        assert_eq!(share_mostly(&bodies, Red), 0.5);
        assert_eq!(share_mostly(&bodies, Blue), 0.25);
        assert_eq!(share_mostly(&bodies, Green), 0.0);
        assert_eq!(share_mostly(&[], Red), 0.0);
    }

    #[test]
    fn body_colours_skip_the_octopus_hull() {
        let part = |color| Part {
            x: 0.0,
            y: 0.0,
            angle: 0.0,
            length: 1.0,
            width: 0.3,
            color,
        };
        let blue = Color::Blue.rgb();
        let parts = [
            part(HULL_COLOR),
            part(blue),
            part(blue),
            part(blue),
            part(blue),
        ];
        assert_eq!(body_colors(Robot::Octopus, &parts), vec![Color::Blue; 4]);
        assert_eq!(
            body_colors(Robot::Snake, &parts),
            [
                Color::Red,
                Color::Blue,
                Color::Blue,
                Color::Blue,
                Color::Blue
            ]
        );
    }

    #[test]
    fn a_prompt_names_at_most_one_colour() {
        assert_eq!(prompt_color("a red snake"), Some(Color::Red));
        assert_eq!(
            prompt_color("a blue snake curled into a circle"),
            Some(Color::Blue)
        );
        assert_eq!(prompt_color("A Green L."), Some(Color::Green));
        assert_eq!(prompt_color("a red and red snake"), Some(Color::Red));
        assert_eq!(prompt_color("a red and blue snake"), None);
        assert_eq!(prompt_color("a rainbow"), None);
        assert_eq!(prompt_color("a vertical line"), None);
        assert_eq!(prompt_color("a reddish snake"), None);
    }

    #[test]
    fn shapes_stay_in_view() {
        let mut rng = StdRng::seed_from_u64(0);
        for shape in Shape::ALL {
            for _ in 0..200 {
                let parts = parts_for(Figure::Snake(shape), &[[0.0; 3]; PARTS], &mut rng);
                assert!(in_view(&parts), "{shape}: {parts:?}");
            }
        }
    }
}
