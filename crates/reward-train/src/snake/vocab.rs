//! The Snake world's vocabulary: the colours and shapes that captions, prompts and the colour
//! check name.
//!
//! They are enums, not strings, so a misspelt name is a compile error, or a parse error that
//! lists the right names, never a caption list that silently comes out empty. Each variant
//! carries the word captions use (`name`, `Display`, serde) and parses from it (`FromStr`).
//! The robots are [`super::world::Robot`]; train/test splits are [`crate::split::Split`].

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// The eight colour names of captions and prompts, with the palette the dataset paints them in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Color {
    /// RGB 220, 30, 30.
    Red,
    /// RGB 245, 140, 20.
    Orange,
    /// RGB 235, 220, 30.
    Yellow,
    /// RGB 30, 170, 40.
    Green,
    /// RGB 30, 60, 220.
    Blue,
    /// RGB 130, 40, 170.
    Purple,
    /// RGB 20, 20, 20.
    Black,
    /// RGB 245, 120, 180.
    Pink,
}

impl Color {
    /// Every colour, in palette order.
    pub const ALL: [Color; 8] = [
        Color::Red,
        Color::Orange,
        Color::Yellow,
        Color::Green,
        Color::Blue,
        Color::Purple,
        Color::Black,
        Color::Pink,
    ];

    /// The rainbow's order along the body.
    pub const RAINBOW: [Color; 5] = [
        Color::Red,
        Color::Orange,
        Color::Yellow,
        Color::Green,
        Color::Blue,
    ];

    /// The word captions use.
    pub fn name(self) -> &'static str {
        match self {
            Color::Red => "red",
            Color::Orange => "orange",
            Color::Yellow => "yellow",
            Color::Green => "green",
            Color::Blue => "blue",
            Color::Purple => "purple",
            Color::Black => "black",
            Color::Pink => "pink",
        }
    }

    /// The palette's RGB value, each channel in [0, 255].
    pub fn rgb(self) -> [f32; 3] {
        match self {
            Color::Red => [220.0, 30.0, 30.0],
            Color::Orange => [245.0, 140.0, 20.0],
            Color::Yellow => [235.0, 220.0, 30.0],
            Color::Green => [30.0, 170.0, 40.0],
            Color::Blue => [30.0, 60.0, 220.0],
            Color::Purple => [130.0, 40.0, 170.0],
            Color::Black => [20.0, 20.0, 20.0],
            Color::Pink => [245.0, 120.0, 180.0],
        }
    }

    /// The palette colour nearest to `rgb` (Euclidean distance in RGB): how captions would name
    /// it.
    pub fn nearest(rgb: [f32; 3]) -> Color {
        let d = |c: Color| -> f32 {
            c.rgb()
                .iter()
                .zip(&rgb)
                .map(|(a, b)| (a - b) * (a - b))
                .sum()
        };
        Color::ALL
            .into_iter()
            .min_by(|a, b| d(*a).total_cmp(&d(*b)))
            .expect("a palette")
    }
}

/// The Snake shapes captions name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Shape {
    /// A straight diagonal line, at least 25 degrees off both axes.
    #[serde(rename = "line")]
    Line,
    /// A straight vertical line.
    #[serde(rename = "vertical")]
    Vertical,
    /// A straight horizontal line.
    #[serde(rename = "horizontal")]
    Horizontal,
    /// One right-angle bend.
    L,
    /// Four half-right-angle bends the same way.
    U,
    /// Sharp bends alternating.
    W,
    /// Four bends of a fifth of a turn each.
    #[serde(rename = "circle")]
    Circle,
}

impl Shape {
    /// Every shape.
    pub const ALL: [Shape; 7] = [
        Shape::Line,
        Shape::Vertical,
        Shape::Horizontal,
        Shape::L,
        Shape::U,
        Shape::W,
        Shape::Circle,
    ];

    /// The word captions and `captions.jsonl` use.
    pub fn name(self) -> &'static str {
        match self {
            Shape::Line => "line",
            Shape::Vertical => "vertical",
            Shape::Horizontal => "horizontal",
            Shape::L => "L",
            Shape::U => "U",
            Shape::W => "W",
            Shape::Circle => "circle",
        }
    }
}

/// A name that is not in the vocabulary.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown {kind} {name:?} (one of: {known})")]
pub struct UnknownName {
    /// What was looked for ("colour", "shape").
    pub kind: &'static str,
    /// The name given.
    pub name: String,
    /// The names there are, comma-separated.
    pub known: String,
}

macro_rules! named {
    ($t:ty, $kind:literal) => {
        impl fmt::Display for $t {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(self.name())
            }
        }

        impl FromStr for $t {
            type Err = UnknownName;
            fn from_str(s: &str) -> Result<Self, UnknownName> {
                <$t>::ALL
                    .into_iter()
                    .find(|v| v.name() == s)
                    .ok_or_else(|| UnknownName {
                        kind: $kind,
                        name: s.to_string(),
                        known: <$t>::ALL.map(|v| v.name()).join(", "),
                    })
            }
        }
    };
}

named!(Color, "colour");
named!(Shape, "shape");

/// `phrase` with "a" or "an" in front, by its first letter ("an orange snake").
pub fn indefinite(phrase: &str) -> String {
    let article = if phrase.starts_with(['a', 'e', 'i', 'o', 'u']) {
        "an"
    } else {
        "a"
    };
    format!("{article} {phrase}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_a_typo_lists_the_names() {
        for c in Color::ALL {
            assert_eq!(c.name().parse::<Color>().unwrap(), c);
            assert_eq!(serde_json::to_string(&c).unwrap(), format!("\"{c}\""));
        }
        for s in Shape::ALL {
            assert_eq!(s.to_string().parse::<Shape>().unwrap(), s);
            assert_eq!(
                serde_json::to_string(&s).unwrap(),
                format!("\"{}\"", s.name())
            );
        }
        let e = "purpel".parse::<Color>().unwrap_err().to_string();
        assert!(
            e.contains("unknown colour \"purpel\"") && e.contains("purple, black"),
            "{e}"
        );
        assert!(
            "l".parse::<Shape>().is_err(),
            "shape names are case-sensitive, as captions"
        );
    }

    #[test]
    fn colours_are_named_by_the_nearest_palette_entry() {
        for c in Color::ALL {
            let rgb = c.rgb();
            assert_eq!(Color::nearest(rgb), c);
            // The dataset's colour noise (up to 18 per channel) keeps the name.
            assert_eq!(Color::nearest(rgb.map(|v| (v + 17.0).min(255.0))), c);
            assert_eq!(Color::nearest(rgb.map(|v| (v - 17.0).max(0.0))), c);
        }
        assert_eq!(Color::nearest([255.0, 0.0, 0.0]), Color::Red);
        assert_eq!(Color::nearest([0.0, 0.0, 255.0]), Color::Blue);
        assert_eq!(Color::nearest([0.0, 0.0, 0.0]), Color::Black);
        assert_eq!(Color::nearest([0.0, 255.0, 0.0]), Color::Green);
    }

    #[test]
    fn the_article_follows_the_first_letter() {
        assert_eq!(indefinite("orange snake"), "an orange snake");
        assert_eq!(indefinite("red L"), "a red L");
        assert_eq!(indefinite("octopus"), "an octopus");
    }
}
