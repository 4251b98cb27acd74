//! The fast path checks itself: before the server reports SERVING, the towers it will serve
//! embed a fixed set of probe images and texts, and their embeddings are compared with the
//! fp32 CPU provider's on the same graph files.
//!
//! OpenVINO's bf16, TensorRT's fp16 and a GPU's kernels each change the arithmetic; a path that
//! is fast but gives other rewards is worse than a slow one. The probes are made here, not read
//! from files, so every server has them: eight images that stress different parts of the vision
//! tower (flat colour, gradients, fine stripes, noise, a Snake-like figure on a plain ground) and
//! eight texts of different lengths. The fidelity of a path is the lowest cosine similarity
//! between its embedding of a probe and the CPU provider's, over both towers.

use std::fmt;

use crate::engine::batcher::BatchModel;
use crate::input::preprocess::{ImageConfig, ImageData, Preprocessor};
use crate::input::tokenize::ClipTokenizer;

/// The probe texts: short and long, plain and odd.
const PROBE_TEXTS: [&str; 8] = [
    "a red snake",
    "a green snake shaped as the letter L",
    "a photo of a robot arm opening a drawer",
    "a rainbow",
    "two blue squares beside a yellow circle on a white table",
    "turn the snake red",
    "an empty room",
    "a long instruction: pick up the small orange block, place it on the plate, then push the plate to the left edge of the table",
];

/// Side of the square probe images before the model's own resize and crop.
const PROBE_SIDE: u32 = 64;

/// The probe images, as raw RGB of [`PROBE_SIDE`] squared pixels.
fn probe_rgb() -> Vec<Vec<u8>> {
    let side = PROBE_SIDE as usize;
    let image = |pixel: &dyn Fn(usize, usize) -> [u8; 3]| -> Vec<u8> {
        (0..side * side)
            .flat_map(|i| pixel(i % side, i / side))
            .collect()
    };
    // A hash of the position and channel: the same noise on every machine.
    let noise = |seed: u32| {
        image(&move |x, y| {
            let value = |c: u32| {
                let mut h = (x as u32).wrapping_mul(73_856_093)
                    ^ (y as u32).wrapping_mul(19_349_663)
                    ^ c.wrapping_mul(83_492_791)
                    ^ seed;
                h = h.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                (h >> 24) as u8
            };
            [value(0), value(1), value(2)]
        })
    };
    let scale = |v: usize| (v * 255 / (side - 1)) as u8;
    vec![
        image(&|_, _| [200, 30, 30]),
        image(&|x, _| [scale(x), scale(x), scale(x)]),
        image(&|x, y| [scale(x), scale(y), 128]),
        image(&|x, _| {
            if x % 4 < 2 {
                [255, 255, 255]
            } else {
                [0, 0, 0]
            }
        }),
        image(&|x, y| {
            if (x / 8 + y / 8) % 2 == 0 {
                [20, 160, 40]
            } else {
                [240, 240, 240]
            }
        }),
        noise(1),
        noise(2),
        // An L of five green segments on white, as the Snake renders it.
        image(&|x, y| {
            let on = (16..24).contains(&x) && (8..48).contains(&y)
                || (16..48).contains(&x) && (40..48).contains(&y);
            if on { [30, 180, 60] } else { [255, 255, 255] }
        }),
    ]
}

/// The probes as tower inputs: preprocessed image tensors and token ids.
pub(crate) struct Probes {
    images: Vec<Vec<f32>>,
    texts: Vec<Vec<i64>>,
}

impl Probes {
    /// The probe set for a model's image transform and tokenizer.
    pub(crate) fn new(image: &ImageConfig, tokenizer: &ClipTokenizer) -> Result<Self, String> {
        let pre = Preprocessor::new(image.clone(), u64::MAX);
        let images = probe_rgb()
            .into_iter()
            .map(|rgb| {
                pre.preprocess(&ImageData::Raw {
                    width: PROBE_SIDE,
                    height: PROBE_SIDE,
                    rgb,
                })
                .map_err(|e| format!("a probe image does not preprocess: {e}"))
            })
            .collect::<Result<_, _>>()?;
        let texts = PROBE_TEXTS
            .iter()
            .map(|t| tokenizer.encode(t).map_err(|e| e.to_string()))
            .collect::<Result<_, _>>()?;
        Ok(Self { images, texts })
    }
}

/// How closely a path's embeddings follow the fp32 CPU provider's: the lowest cosine per tower.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Fidelity {
    /// Lowest cosine over the probe images.
    pub vision: f32,
    /// Lowest cosine over the probe texts.
    pub text: f32,
}

impl Fidelity {
    /// The reference path itself.
    pub(crate) const EXACT: Self = Self {
        vision: 1.0,
        text: 1.0,
    };

    /// The lower of the two towers' figures.
    pub(crate) fn lowest(&self) -> f32 {
        self.vision.min(self.text)
    }
}

impl fmt::Display for Fidelity {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "vision {:.6}, text {:.6}", self.vision, self.text)
    }
}

/// Runs the probes through the served towers and the reference towers and compares them.
pub(crate) fn measure<V, T, RV, RT>(
    probes: &Probes,
    (vision, text): (&mut V, &mut T),
    (reference_vision, reference_text): (&mut RV, &mut RT),
) -> Result<Fidelity, String>
where
    V: BatchModel<Input = Vec<f32>>,
    T: BatchModel<Input = Vec<i64>>,
    RV: BatchModel<Input = Vec<f32>>,
    RT: BatchModel<Input = Vec<i64>>,
{
    let served = vision.run(&probes.images)?;
    let reference = reference_vision.run(&probes.images)?;
    let vision = lowest_cosine(&served, &reference);
    let served = text.run(&probes.texts)?;
    let reference = reference_text.run(&probes.texts)?;
    let text = lowest_cosine(&served, &reference);
    Ok(Fidelity { vision, text })
}

/// The lowest cosine similarity between matching rows (0 for a row of zeros or NaN).
fn lowest_cosine(a: &[Vec<f32>], b: &[Vec<f32>]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| {
            let dot: f64 = x
                .iter()
                .zip(y)
                .map(|(p, q)| f64::from(*p) * f64::from(*q))
                .sum();
            let norm = |v: &[f32]| v.iter().map(|p| f64::from(*p).powi(2)).sum::<f64>().sqrt();
            let cos = dot / (norm(x) * norm(y));
            if cos.is_finite() { cos as f32 } else { 0.0 }
        })
        .fold(1.0, f32::min)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A tower that returns its input's first values, perturbed by `noise` in its first value.
    struct Echo {
        noise: f32,
    }

    impl BatchModel for Echo {
        type Input = Vec<f32>;
        fn run(&mut self, inputs: &[Vec<f32>]) -> Result<Vec<Vec<f32>>, String> {
            Ok(inputs
                .iter()
                .map(|x| {
                    let mut row: Vec<f32> = x[..16].to_vec();
                    row[0] += self.noise;
                    row
                })
                .collect())
        }
    }

    /// A text tower of token ids as floats.
    struct Ids;

    impl BatchModel for Ids {
        type Input = Vec<i64>;
        fn run(&mut self, inputs: &[Vec<i64>]) -> Result<Vec<Vec<f32>>, String> {
            Ok(inputs
                .iter()
                .map(|x| x.iter().map(|&t| t as f32).collect())
                .collect())
        }
    }

    fn probes() -> Probes {
        let tokenizer = ClipTokenizer::from_file(
            &std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("models/tiny-clip/tokenizer.json"),
            77,
        )
        .unwrap();
        Probes::new(&ImageConfig::default(), &tokenizer).unwrap()
    }

    #[test]
    fn the_probe_images_differ_from_each_other_and_are_the_same_every_time() {
        let rgb = probe_rgb();
        assert_eq!(rgb.len(), 8);
        for (i, a) in rgb.iter().enumerate() {
            assert_eq!(a.len(), (PROBE_SIDE * PROBE_SIDE * 3) as usize);
            for b in &rgb[i + 1..] {
                assert_ne!(a, b);
            }
        }
        assert_eq!(rgb, probe_rgb());
    }

    #[test]
    fn identical_towers_are_exact_and_a_perturbed_one_scores_below_one() {
        let probes = probes();
        let exact = measure(
            &probes,
            (&mut Echo { noise: 0.0 }, &mut Ids),
            (&mut Echo { noise: 0.0 }, &mut Ids),
        )
        .unwrap();
        assert_eq!(exact, Fidelity::EXACT);
        let off = measure(
            &probes,
            (&mut Echo { noise: 5.0 }, &mut Ids),
            (&mut Echo { noise: 0.0 }, &mut Ids),
        )
        .unwrap();
        assert!(off.vision < 0.99, "{off}");
        assert_eq!(off.text, 1.0);
        assert_eq!(off.lowest(), off.vision);
    }

    #[test]
    fn a_row_of_zeros_or_nan_counts_as_no_fidelity() {
        assert_eq!(lowest_cosine(&[vec![0.0, 0.0]], &[vec![1.0, 0.0]]), 0.0);
        assert_eq!(
            lowest_cosine(&[vec![f32::NAN, 1.0]], &[vec![1.0, 0.0]]),
            0.0
        );
        assert!(
            (lowest_cosine(&[vec![1.0, 1.0]], &[vec![1.0, 0.0]]) - std::f32::consts::FRAC_1_SQRT_2)
                .abs()
                < 1e-6
        );
    }
}
