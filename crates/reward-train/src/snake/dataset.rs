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
use serde::Serialize;

use super::render::Renderer;
use super::world::{
    ARENA, HULL_COLOR, HULL_SIDE, JOINTS, PARTS, Part, Robot, SEGMENT_LENGTH, SEGMENT_WIDTH,
    snake_layout,
};

/// The named colours captions use, with their RGB values.
pub const COLORS: [(&str, [f32; 3]); 8] = [
    ("red", [220.0, 30.0, 30.0]),
    ("orange", [245.0, 140.0, 20.0]),
    ("yellow", [235.0, 220.0, 30.0]),
    ("green", [30.0, 170.0, 40.0]),
    ("blue", [30.0, 60.0, 220.0]),
    ("purple", [130.0, 40.0, 170.0]),
    ("black", [20.0, 20.0, 20.0]),
    ("pink", [245.0, 120.0, 180.0]),
];

/// The rainbow's order along the body.
pub const RAINBOW: [&str; 5] = ["red", "orange", "yellow", "green", "blue"];

/// The Snake shapes captions name.
pub const SHAPES: [&str; 7] = ["line", "vertical", "horizontal", "L", "U", "W", "circle"];

/// One generated picture's attributes and captions (a line of `captions.jsonl`).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Sample {
    /// Image path relative to the dataset directory.
    pub image: String,
    /// Captions that describe it.
    pub captions: Vec<String>,
    /// Which robot.
    pub robot: Robot,
    /// Shape of a Snake (one of [`SHAPES`]), or "none" for the Octopus.
    pub shape: String,
    /// Colour name of each part.
    pub colors: Vec<String>,
    /// The single colour of the body when there is one.
    pub dominant_color: Option<String>,
    /// Whether the body is coloured red, orange, yellow, green, blue in order.
    pub rainbow: bool,
    /// "train" or "test".
    pub split: String,
}

fn rgb(name: &str) -> [f32; 3] {
    COLORS
        .iter()
        .find(|c| c.0 == name)
        .map(|c| c.1)
        .expect("a named colour")
}

/// Joint bends and heading for a named Snake shape.
fn shape_pose(shape: &str, rng: &mut StdRng) -> (f32, [f32; JOINTS]) {
    let small = |rng: &mut StdRng| rng.random_range(-0.12..0.12);
    let sign = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
    let mut bends: [f32; JOINTS] = std::array::from_fn(|_| small(rng));
    let heading = match shape {
        "vertical" => FRAC_PI_2 * sign + small(rng),
        "horizontal" => (if rng.random_bool(0.5) { 0.0 } else { PI }) + small(rng),
        // Diagonal straight lines: at least 25 degrees away from both axes.
        "line" => {
            let tilt = rng.random_range(0.45..1.12f32) * sign;
            tilt + if rng.random_bool(0.5) { 0.0 } else { PI }
        }
        _ => rng.random_range(-PI..PI),
    };
    match shape {
        "L" => {
            let j = if rng.random_bool(0.5) { 1 } else { 2 };
            bends[j] = sign * (FRAC_PI_2 + small(rng));
        }
        "U" => {
            bends[0] = sign * (FRAC_PI_2 + small(rng)) * 0.5;
            bends[1] = sign * (FRAC_PI_2 + small(rng)) * 0.5;
            bends[2] = sign * (FRAC_PI_2 + small(rng)) * 0.5;
            bends[3] = sign * (FRAC_PI_2 + small(rng)) * 0.5;
        }
        "W" => {
            let amp = rng.random_range(1.7..2.2f32);
            for (j, b) in bends.iter_mut().enumerate() {
                *b = if j % 2 == 0 { sign * amp } else { -sign * amp } + small(rng);
            }
            bends[0] *= 0.5;
        }
        "circle" => {
            for b in &mut bends {
                *b = sign * (2.0 * PI / PARTS as f32 + small(rng) * 0.5);
            }
        }
        _ => {}
    }
    (heading, bends)
}

/// Draws one sample's parts: pose, size jitter and colours.
fn parts_for(
    robot: Robot,
    shape: &str,
    colors: &[[f32; 3]; PARTS],
    rng: &mut StdRng,
) -> [Part; PARTS] {
    let scale = rng.random_range(0.85..1.1f32);
    let thickness = rng.random_range(0.7..1.4f32);
    let (length, width) = (SEGMENT_LENGTH * scale, SEGMENT_WIDTH * scale * thickness);
    let (ox, oy) = (rng.random_range(-0.5..0.5), rng.random_range(-0.5..0.5));
    match robot {
        Robot::Snake => {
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
        Robot::Octopus => {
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

/// `phrase` with "a" or "an" in front, by its first letter.
fn indefinite(phrase: &str) -> String {
    let article = if phrase.starts_with(['a', 'e', 'i', 'o', 'u']) {
        "an"
    } else {
        "a"
    };
    format!("{article} {phrase}")
}

/// Captions for a sample's attributes.
pub fn captions(
    robot: Robot,
    shape: &str,
    colors: &[String],
    dominant: Option<&str>,
    rainbow: bool,
) -> Vec<String> {
    let noun = match robot {
        Robot::Snake => "snake",
        Robot::Octopus => "octopus",
    };
    let color_words: String = if rainbow {
        "rainbow-colored".into()
    } else if let Some(c) = dominant {
        c.to_string()
    } else {
        let mut distinct: Vec<&String> = Vec::new();
        for c in colors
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
    if robot == Robot::Octopus {
        out.push("an octopus".into());
        out.push(indefinite(&format!("{color_words} octopus with four arms")));
        return out;
    }
    let c = if rainbow {
        "rainbow"
    } else {
        color_words.as_str()
    };
    let shaped: Vec<String> = match shape {
        "line" => vec![
            indefinite(&format!("{c} line")),
            indefinite(&format!("{c} snake in a straight line")),
            "a straight line".into(),
        ],
        "vertical" => vec![
            indefinite(&format!("{c} vertical line")),
            "a vertical line".into(),
            format!("a vertical {c} snake"),
        ],
        "horizontal" => vec![
            indefinite(&format!("{c} horizontal line")),
            "a horizontal line".into(),
            format!("a horizontal {c} snake"),
        ],
        "L" => vec![
            indefinite(&format!("{c} L")),
            indefinite(&format!("{c} snake shaped as the letter L")),
            "the letter L".into(),
        ],
        "U" => vec![
            indefinite(&format!("{c} U")),
            indefinite(&format!("{c} snake bent into a U")),
            "the letter U".into(),
        ],
        "W" => vec![
            indefinite(&format!("{c} W")),
            indefinite(&format!("{c} zigzag")),
            indefinite(&format!("{c} snake shaped as the letter W")),
            "a zigzag".into(),
        ],
        "circle" => vec![
            indefinite(&format!("{c} circle")),
            indefinite(&format!("{c} snake curled into a circle")),
            "a circle".into(),
        ],
        _ => vec![],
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
    let robot = if rng.random_bool(0.2) {
        Robot::Octopus
    } else {
        Robot::Snake
    };
    let shape = match robot {
        Robot::Snake => *SHAPES.choose(&mut rng).expect("shapes"),
        Robot::Octopus => "none",
    };
    let names: Vec<&str> = COLORS.iter().map(|c| c.0).collect();
    let mode = rng.random_range(0..10);
    let (rainbow, mut color_names): (bool, Vec<String>) = match (robot, mode) {
        (Robot::Snake, 0..=1) => {
            let mut r: Vec<String> = RAINBOW.iter().map(|s| s.to_string()).collect();
            if rng.random_bool(0.5) {
                r.reverse();
            }
            (true, r)
        }
        (_, 2..=3) => (
            false,
            (0..PARTS)
                .map(|_| names.choose(&mut rng).expect("colours").to_string())
                .collect(),
        ),
        _ => {
            let c = names.choose(&mut rng).expect("colours").to_string();
            (false, vec![c; PARTS])
        }
    };
    if robot == Robot::Octopus {
        color_names[0] = "red".into();
    }
    let body = if robot == Robot::Octopus {
        &color_names[1..]
    } else {
        &color_names[..]
    };
    let dominant = (!rainbow && body.iter().all(|c| *c == body[0])).then(|| body[0].clone());
    // Colour noise per part, then the pose.
    let colors: [[f32; 3]; PARTS] = std::array::from_fn(|i| {
        let base = if robot == Robot::Octopus && i == 0 {
            HULL_COLOR
        } else {
            rgb(&color_names[i])
        };
        base.map(|v| (v + rng.random_range(-18.0..18.0)).clamp(0.0, 255.0))
    });
    let parts = parts_for(robot, shape, &colors, &mut rng);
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
    let caps = captions(robot, shape, &color_names, dominant.as_deref(), rainbow);
    let sample = Sample {
        image: format!("images/{index:06}.png"),
        captions: caps,
        robot,
        shape: shape.to_string(),
        colors: color_names,
        dominant_color: dominant,
        rainbow,
        split: if rng.random_bool(test_fraction) {
            "test"
        } else {
            "train"
        }
        .into(),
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

/// The palette colour nearest to `rgb` (Euclidean distance in RGB): how captions would name it.
pub fn color_name(rgb: [f32; 3]) -> &'static str {
    let d = |c: &[f32; 3]| -> f32 { c.iter().zip(&rgb).map(|(a, b)| (a - b) * (a - b)).sum() };
    COLORS
        .iter()
        .min_by(|a, b| d(&a.1).total_cmp(&d(&b.1)))
        .expect("a palette")
        .0
}

/// The colour names of a robot's body: the Snake's five segments, or the Octopus's four arms (its
/// hull is always red).
pub fn body_color_names(robot: Robot, parts: &[Part]) -> Vec<&'static str> {
    let skip = usize::from(robot == Robot::Octopus);
    parts
        .iter()
        .skip(skip)
        .map(|p| color_name(p.color))
        .collect()
}

/// Whether more than half of `names` are `color` (3 of 5 Snake segments, 3 of 4 Octopus arms).
pub fn mostly(names: &[&str], color: &str) -> bool {
    2 * names.iter().filter(|n| **n == color).count() > names.len()
}

/// The share (0 to 1) of `bodies` (one list of colour names per roll-out) that are mostly `color`.
pub fn share_mostly(bodies: &[Vec<&str>], color: &str) -> f64 {
    if bodies.is_empty() {
        return 0.0;
    }
    bodies.iter().filter(|b| mostly(b, color)).count() as f64 / bodies.len() as f64
}

/// The one palette colour `prompt` names ("a red snake" is red), or `None` when it names none or
/// several.
pub fn prompt_color(prompt: &str) -> Option<&'static str> {
    let mut found: Option<&'static str> = None;
    for word in prompt
        .split(|c: char| !c.is_alphanumeric())
        .map(str::to_lowercase)
    {
        if let Some(c) = COLORS.iter().find(|c| c.0 == word) {
            if found.is_some_and(|f| f != c.0) {
                return None;
            }
            found = Some(c.0);
        }
    }
    found
}

/// Keeps every sample inside the camera's view (used by tests and as a sanity check).
pub fn in_view(parts: &[Part]) -> bool {
    parts.iter().all(|p| p.x.abs() < ARENA && p.y.abs() < ARENA)
}

#[cfg(test)]
mod tests {
    use super::*;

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
        let red = vec!["red".to_string(); 5];
        let caps = captions(Robot::Snake, "L", &red, Some("red"), false);
        assert!(caps.contains(&"a red snake".to_string()));
        assert!(caps.contains(&"a red L".to_string()));
        assert!(caps.contains(&"a red snake shaped as the letter L".to_string()));
        let rainbow: Vec<String> = RAINBOW.iter().map(|s| s.to_string()).collect();
        let caps = captions(Robot::Snake, "circle", &rainbow, None, true);
        assert!(caps.contains(&"a rainbow".to_string()));
        let oct = captions(Robot::Octopus, "none", &red, Some("red"), false);
        assert!(
            oct.contains(&"a red octopus".to_string()) && oct.contains(&"an octopus".to_string())
        );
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
    fn colours_are_named_by_the_nearest_palette_entry() {
        for (name, rgb) in COLORS {
            assert_eq!(color_name(rgb), name);
            // The dataset's colour noise (up to 18 per channel) keeps the name.
            assert_eq!(color_name(rgb.map(|v| (v + 17.0).min(255.0))), name);
            assert_eq!(color_name(rgb.map(|v| (v - 17.0).max(0.0))), name);
        }
        assert_eq!(color_name([255.0, 0.0, 0.0]), "red");
        assert_eq!(color_name([0.0, 0.0, 255.0]), "blue");
        assert_eq!(color_name([0.0, 0.0, 0.0]), "black");
        assert_eq!(color_name([0.0, 255.0, 0.0]), "green");
    }

    #[test]
    fn most_of_a_body_and_the_share_of_roll_outs() {
        assert!(mostly(&["red", "red", "red", "blue", "green"], "red"));
        assert!(!mostly(&["red", "red", "blue", "blue", "green"], "red"));
        // Octopus arms: 3 of 4 is most, 2 of 4 is not.
        assert!(mostly(&["blue", "blue", "red", "blue"], "blue"));
        assert!(!mostly(&["blue", "blue", "red", "red"], "blue"));
        let bodies = vec![
            vec!["red"; 5],
            vec!["red", "red", "red", "pink", "pink"],
            vec!["red", "red", "pink", "pink", "pink"],
            vec!["blue"; 5],
        ];
        assert_eq!(share_mostly(&bodies, "red"), 0.5);
        assert_eq!(share_mostly(&bodies, "blue"), 0.25);
        assert_eq!(share_mostly(&bodies, "green"), 0.0);
        assert_eq!(share_mostly(&[], "red"), 0.0);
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
        let blue = rgb("blue");
        let parts = [
            part(HULL_COLOR),
            part(blue),
            part(blue),
            part(blue),
            part(blue),
        ];
        assert_eq!(body_color_names(Robot::Octopus, &parts), vec!["blue"; 4]);
        assert_eq!(
            body_color_names(Robot::Snake, &parts),
            vec!["red", "blue", "blue", "blue", "blue"]
        );
    }

    #[test]
    fn a_prompt_names_at_most_one_colour() {
        assert_eq!(prompt_color("a red snake"), Some("red"));
        assert_eq!(
            prompt_color("a blue snake curled into a circle"),
            Some("blue")
        );
        assert_eq!(prompt_color("A Green L."), Some("green"));
        assert_eq!(prompt_color("a red and red snake"), Some("red"));
        assert_eq!(prompt_color("a red and blue snake"), None);
        assert_eq!(prompt_color("a rainbow"), None);
        assert_eq!(prompt_color("a vertical line"), None);
        assert_eq!(prompt_color("a reddish snake"), None);
    }

    #[test]
    fn shapes_stay_in_view() {
        let mut rng = StdRng::seed_from_u64(0);
        for shape in SHAPES {
            for _ in 0..200 {
                let parts = parts_for(Robot::Snake, shape, &[[0.0; 3]; PARTS], &mut rng);
                assert!(in_view(&parts), "{shape}: {parts:?}");
            }
        }
    }
}
