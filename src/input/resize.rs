//! The bicubic resize and centre crop of CLIP's transform, done on the crop only.
//!
//! OpenAI's transform resizes the shortest edge to `S` and then keeps the centre `S x S`. Done
//! literally, a 1 x 100000 image becomes 224 x 22,400,000 pixels (15 GB) before the crop throws
//! almost all of it away. PIL can resize a source box instead of the whole image, and so can
//! `fast_image_resize`: the filter's weights for an output pixel depend only on its centre in
//! source coordinates and the scale, and pixels outside the box still feed the kernel. So this
//! module resizes exactly the source region that survives the crop, with the same scale and the
//! same pixel centres as the full resize: the output is the same image (to rounding in the last
//! bit of a weight), and the work and memory are `O(S x S)` plus the source rows the vertical
//! filter reads, whatever the aspect ratio.
//!
//! Like PIL, it runs a horizontal pass and then a vertical pass, each rounded to 8 bits; the
//! horizontal pass covers only the rows the vertical pass reads.

use fast_image_resize::images::{Image, ImageRef};
use fast_image_resize::{FilterType, PixelType, ResizeAlg, ResizeOptions, Resizer};

/// Catmull-Rom's support radius at scale 1 (PIL's bicubic, `a = -0.5`).
const BICUBIC_SUPPORT: f64 = 2.0;

/// Dimensions after resizing the shortest edge to `target` (torchvision's rule for an int size).
pub(crate) fn resized_dims(width: u32, height: u32, target: u32) -> (u64, u64) {
    let long_for = |long: u32, short: u32| u64::from(target) * u64::from(long) / u64::from(short);
    if width <= height {
        (u64::from(target), long_for(height, width))
    } else {
        (long_for(width, height), u64::from(target))
    }
}

/// Python's `round`: halves go to the even neighbour.
pub(crate) fn round_half_even(x: f64) -> f64 {
    let r = x.round();
    if (x - x.trunc()).abs() == 0.5 && r % 2.0 != 0.0 {
        r - x.signum()
    } else {
        r
    }
}

/// One axis of the plan: where the crop starts in the resized image and the scale to the source.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Axis {
    /// Source pixels on this axis.
    source: u32,
    /// Pixels on this axis after the full resize.
    resized: u64,
    /// First kept pixel of the resized image: `round((resized - crop) / 2)`.
    offset: u64,
    /// Source pixels per resized pixel.
    scale: f64,
}

impl Axis {
    fn new(source: u32, resized: u64, crop: u32) -> Self {
        let offset = round_half_even((resized - u64::from(crop)) as f64 / 2.0) as u64;
        Self {
            source,
            resized,
            offset,
            scale: f64::from(source) / resized as f64,
        }
    }

    /// Whether this axis keeps its size (no filtering, only a crop).
    fn unscaled(&self) -> bool {
        u64::from(self.source) == self.resized
    }

    /// The crop's left (or top) edge in source coordinates.
    fn source_start(&self) -> f64 {
        self.offset as f64 * self.scale
    }

    /// Source pixels `[first, last)` the filter reads for `crop` output pixels.
    fn source_span(&self, crop: u32) -> (u32, u32) {
        if self.unscaled() {
            let first = self.offset as u32;
            return (first, first + crop);
        }
        let radius = BICUBIC_SUPPORT * self.scale.max(1.0);
        let first_centre = (self.offset as f64 + 0.5) * self.scale;
        let last_centre = (self.offset as f64 + f64::from(crop) - 0.5) * self.scale;
        // One pixel of slack on each side covers rounding in the filter's own bounds.
        let first = ((first_centre - radius).floor() - 1.0).max(0.0) as u32;
        let last = ((last_centre + radius).ceil() + 1.0).min(f64::from(self.source)) as u32;
        (first, last)
    }
}

/// How one image becomes its `crop x crop` centre: which source region is resized, and how.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CropPlan {
    crop: u32,
    x: Axis,
    y: Axis,
}

impl CropPlan {
    /// The plan for a `width x height` source, shortest edge resized to `shortest_edge`, centre
    /// `crop x crop` kept. `None` when the resized image would be smaller than the crop.
    pub fn new(width: u32, height: u32, shortest_edge: u32, crop: u32) -> Option<Self> {
        if width == 0 || height == 0 || crop == 0 {
            return None;
        }
        let (new_w, new_h) = resized_dims(width, height, shortest_edge);
        if new_w < u64::from(crop) || new_h < u64::from(crop) {
            return None;
        }
        Some(Self {
            crop,
            x: Axis::new(width, new_w, crop),
            y: Axis::new(height, new_h, crop),
        })
    }

    /// Size of the full resize that this plan avoids, `(width, height)`.
    pub fn resized_dims(&self) -> (u64, u64) {
        (self.x.resized, self.y.resized)
    }

    /// Bytes of the intermediate images this plan allocates (the horizontal pass and the crop).
    pub fn working_bytes(&self) -> u64 {
        let (first, last) = self.y.source_span(self.crop);
        let crop = u64::from(self.crop);
        3 * crop * (u64::from(last - first) + crop)
    }

    /// Resizes and crops packed RGB8 pixels of the planned size into `crop x crop` RGB8 pixels.
    pub fn run(&self, rgb: &[u8]) -> Result<Vec<u8>, String> {
        let (width, crop) = (self.x.source, self.crop);
        let row_bytes = width as usize * 3;
        if rgb.len() != row_bytes * self.y.source as usize {
            return Err(format!(
                "expected {}x{} RGB pixels, got {} bytes",
                width,
                self.y.source,
                rgb.len()
            ));
        }
        let options =
            ResizeOptions::new().resize_alg(ResizeAlg::Convolution(FilterType::CatmullRom));
        let mut resizer = Resizer::new();
        let fail = |e: &dyn std::fmt::Display| format!("resize failed: {e}");

        // The source rows the vertical pass reads, horizontally resized to the crop's columns.
        let (first, last) = self.y.source_span(crop);
        let rows = last - first;
        let band = &rgb[first as usize * row_bytes..last as usize * row_bytes];
        let horizontal = if self.x.unscaled() {
            let left = self.x.offset as usize * 3;
            band.chunks_exact(row_bytes)
                .flat_map(|row| &row[left..left + crop as usize * 3])
                .copied()
                .collect()
        } else {
            let src = ImageRef::new(width, rows, band, PixelType::U8x3).map_err(|e| fail(&e))?;
            let mut dst = Image::new(crop, rows, PixelType::U8x3);
            // Rounding must not push the box past the image's edge.
            let left = self.x.source_start();
            let box_width = (f64::from(crop) * self.x.scale).min(f64::from(width) - left);
            let options = options.crop(left, 0.0, box_width, f64::from(rows));
            resizer
                .resize(&src, &mut dst, &options)
                .map_err(|e| fail(&e))?;
            dst.into_vec()
        };

        // The vertical pass, over the band.
        if self.y.unscaled() {
            return Ok(horizontal);
        }
        let src = ImageRef::new(crop, rows, &horizontal, PixelType::U8x3).map_err(|e| fail(&e))?;
        let mut dst = Image::new(crop, crop, PixelType::U8x3);
        let top = self.y.source_start() - f64::from(first);
        let box_height = (f64::from(crop) * self.y.scale).min(f64::from(rows) - top);
        let options = options.crop(0.0, top, f64::from(crop), box_height);
        resizer
            .resize(&src, &mut dst, &options)
            .map_err(|e| fail(&e))?;
        Ok(dst.into_vec())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The literal transform: resize the whole image (two passes, like PIL), then crop.
    fn full_resize_then_crop(w: u32, h: u32, rgb: &[u8], edge: u32, crop: u32) -> Vec<u8> {
        let (nw, nh) = resized_dims(w, h, edge);
        let (nw, nh) = (nw as u32, nh as u32);
        let options =
            ResizeOptions::new().resize_alg(ResizeAlg::Convolution(FilterType::CatmullRom));
        let mut resizer = Resizer::new();
        let src = ImageRef::new(w, h, rgb, PixelType::U8x3).unwrap();
        let mut horizontal = Image::new(nw, h, PixelType::U8x3);
        resizer.resize(&src, &mut horizontal, &options).unwrap();
        let mut full = Image::new(nw, nh, PixelType::U8x3);
        resizer.resize(&horizontal, &mut full, &options).unwrap();
        let full = full.into_vec();
        let left = round_half_even(f64::from(nw - crop) / 2.0) as usize;
        let top = round_half_even(f64::from(nh - crop) / 2.0) as usize;
        (0..crop as usize)
            .flat_map(|y| {
                let start = ((top + y) * nw as usize + left) * 3;
                full[start..start + crop as usize * 3].to_vec()
            })
            .collect()
    }

    fn pattern(w: u32, h: u32) -> Vec<u8> {
        (0..w * h)
            .flat_map(|i| {
                let (x, y) = (i % w, i / w);
                [
                    ((x * 37 + y * 11) % 256) as u8,
                    ((x ^ y) * 5 % 256) as u8,
                    ((x * x + 3 * y) % 251) as u8,
                ]
            })
            .collect()
    }

    #[test]
    fn resized_dims_follow_torchvision() {
        assert_eq!(resized_dims(640, 480, 224), (298, 224));
        assert_eq!(resized_dims(480, 640, 224), (224, 298));
        assert_eq!(resized_dims(64, 64, 224), (224, 224));
        assert_eq!(resized_dims(1, 100_000, 224), (224, 22_400_000));
    }

    #[test]
    fn python_rounding() {
        assert_eq!(round_half_even(0.5), 0.0);
        assert_eq!(round_half_even(1.5), 2.0);
        assert_eq!(round_half_even(2.5), 2.0);
        assert_eq!(round_half_even(37.0), 37.0);
        assert_eq!(round_half_even(36.6), 37.0);
    }

    #[test]
    fn the_crop_equals_the_full_resize_cropped() {
        // Up- and downscaling, both orientations, odd offsets, unscaled axes, extreme ratios.
        let shapes = [
            (64, 64),
            (640, 480),
            (480, 640),
            (225, 224),
            (224, 300),
            (300, 224),
            (1, 400),
            (400, 1),
            (3, 2000),
            (2000, 7),
            (97, 1003),
            (1500, 1499),
        ];
        for (w, h) in shapes {
            let rgb = pattern(w, h);
            let plan = CropPlan::new(w, h, 224, 224).unwrap();
            let fast = plan.run(&rgb).unwrap();
            let slow = full_resize_then_crop(w, h, &rgb, 224, 224);
            assert_eq!(fast.len(), slow.len(), "{w}x{h}");
            let worst = fast
                .iter()
                .zip(&slow)
                .map(|(a, b)| a.abs_diff(*b))
                .max()
                .unwrap();
            assert!(worst <= 2, "{w}x{h}: differs by {worst} grey levels");
        }
    }

    #[test]
    fn every_size_has_a_plan_that_runs_and_agrees() {
        // Floating-point edges: crop boxes must never leave the image, whatever the size.
        for w in (1..=700).step_by(37) {
            for h in (1..=700).step_by(53) {
                let rgb = pattern(w, h);
                let plan = CropPlan::new(w, h, 224, 224).unwrap();
                let fast = plan.run(&rgb).unwrap_or_else(|e| panic!("{w}x{h}: {e}"));
                if w.max(h) <= 300 {
                    let slow = full_resize_then_crop(w, h, &rgb, 224, 224);
                    let worst = fast.iter().zip(&slow).map(|(a, b)| a.abs_diff(*b)).max();
                    // PIL itself is the reference (tests/fidelity.rs); against the full
                    // resize, weights rounded in another last bit may move a pixel by 2.
                    assert!(worst <= Some(2), "{w}x{h}: {worst:?}");
                }
            }
        }
    }

    #[test]
    fn extreme_aspect_ratios_cost_a_crop_not_a_resize() {
        let rgb = vec![200u8; 100_000 * 3];
        for (w, h) in [(1, 100_000), (100_000, 1)] {
            let plan = CropPlan::new(w, h, 224, 224).unwrap();
            assert!(
                plan.working_bytes() < 1 << 20,
                "{w}x{h}: {}",
                plan.working_bytes()
            );
            let out = plan.run(&rgb).unwrap();
            assert_eq!(out.len(), 224 * 224 * 3);
            assert!(out.iter().all(|&v| v == 200), "{w}x{h}");
        }
    }

    #[test]
    fn crops_larger_than_the_resize_have_no_plan() {
        assert!(CropPlan::new(10, 10, 100, 224).is_none());
        assert!(CropPlan::new(0, 10, 224, 224).is_none());
    }
}
