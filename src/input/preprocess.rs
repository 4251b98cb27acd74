//! Image preprocessing that matches OpenAI's CLIP transform.
//!
//! A reward is only as good as its fidelity to what CLIP saw in training, so this follows OpenAI's
//! pipeline step by step: decode (PNG or JPEG, EXIF orientation applied), drop alpha / expand grey
//! to RGB, bicubic resize of the shortest edge to `S` (long edge `int(S * long / short)`), centre
//! crop `S x S` at offsets `round((H - S) / 2)` (Python's round half to even), scale to [0, 1] and
//! normalise per channel. The bicubic resize is `fast_image_resize`'s Catmull-Rom, run as a
//! horizontal then a vertical pass like PIL, which lands within one grey level of PIL.
//!
//! Size limits are checked from the header before any pixel is decoded, so a hostile file cannot
//! make the server allocate gigabytes.

use std::io::Cursor;

use image::{DynamicImage, ImageDecoder, ImageFormat, ImageReader};
use thiserror::Error;

use crate::input::resize::CropPlan;

/// One frame as a caller sends it.
#[derive(Debug, Clone, PartialEq)]
pub enum ImageData {
    /// PNG or JPEG file bytes.
    Encoded(Vec<u8>),
    /// Row-major RGB pixels, 3 bytes a pixel.
    Raw {
        /// Width in pixels.
        width: u32,
        /// Height in pixels.
        height: u32,
        /// `width * height * 3` bytes.
        rgb: Vec<u8>,
    },
}

/// Why one image could not be turned into a tensor.
#[derive(Debug, Error, PartialEq)]
pub enum PreprocessError {
    /// The bytes are empty.
    #[error("image is empty")]
    Empty,
    /// The bytes are not a PNG or JPEG file.
    #[error("unsupported image format (send PNG or JPEG file bytes, or raw RGB)")]
    UnsupportedFormat,
    /// A width or height of zero.
    #[error("image has zero size ({width}x{height})")]
    ZeroSize {
        /// Width in pixels.
        width: u32,
        /// Height in pixels.
        height: u32,
    },
    /// More pixels than the server accepts.
    #[error("image is {width}x{height} = {pixels} pixels, more than the limit of {limit}")]
    TooLarge {
        /// Width in pixels.
        width: u32,
        /// Height in pixels.
        height: u32,
        /// `width * height`.
        pixels: u64,
        /// The configured limit.
        limit: u64,
    },
    /// Raw RGB of the wrong length.
    #[error("raw rgb has {actual} bytes but {width}x{height}x3 needs {expected}")]
    WrongLength {
        /// Width in pixels.
        width: u32,
        /// Height in pixels.
        height: u32,
        /// Bytes needed.
        expected: u64,
        /// Bytes sent.
        actual: u64,
    },
    /// The decoder failed on the file's contents.
    #[error("cannot decode image: {0}")]
    Decode(String),
}

/// The CLIP image transform's parameters, as read from `preprocessor_config.json`.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageConfig {
    /// Target of the shortest edge after resizing.
    pub shortest_edge: u32,
    /// Side of the square centre crop: the model's input size.
    pub crop_size: u32,
    /// Multiplier from 0..255 to 0..1.
    pub rescale_factor: f32,
    /// Per-channel mean subtracted after rescaling.
    pub mean: [f32; 3],
    /// Per-channel standard deviation divided by after subtracting the mean.
    pub std: [f32; 3],
}

impl Default for ImageConfig {
    /// OpenAI's CLIP ViT-B/32 transform.
    fn default() -> Self {
        Self {
            shortest_edge: 224,
            crop_size: 224,
            rescale_factor: 1.0 / 255.0,
            mean: [0.481_454_66, 0.457_827_5, 0.408_210_73],
            std: [0.268_629_54, 0.261_302_6, 0.275_777_1],
        }
    }
}

/// Turns frames into normalised CHW tensors for the vision tower.
#[derive(Debug, Clone)]
pub struct Preprocessor {
    config: ImageConfig,
    max_pixels: u64,
}

impl Preprocessor {
    /// A preprocessor for `config` that refuses images of more than `max_pixels` pixels.
    pub fn new(config: ImageConfig, max_pixels: u64) -> Self {
        Self { config, max_pixels }
    }

    /// The transform's parameters.
    pub fn config(&self) -> &ImageConfig {
        &self.config
    }

    /// Floats in one output tensor: `3 * S * S`.
    fn tensor_len(&self) -> usize {
        let s = self.config.crop_size as usize;
        3 * s * s
    }

    /// Checks what can be checked without decoding: emptiness, raw sizes and lengths.
    pub fn check(&self, image: &ImageData) -> Result<(), PreprocessError> {
        match image {
            ImageData::Encoded(bytes) if bytes.is_empty() => Err(PreprocessError::Empty),
            ImageData::Encoded(_) => Ok(()),
            ImageData::Raw { width, height, rgb } => {
                self.check_size(*width, *height)?;
                let expected = u64::from(*width) * u64::from(*height) * 3;
                if rgb.len() as u64 != expected {
                    return Err(PreprocessError::WrongLength {
                        width: *width,
                        height: *height,
                        expected,
                        actual: rgb.len() as u64,
                    });
                }
                Ok(())
            }
        }
    }

    fn check_size(&self, width: u32, height: u32) -> Result<(), PreprocessError> {
        if width == 0 || height == 0 {
            return Err(PreprocessError::ZeroSize { width, height });
        }
        let pixels = u64::from(width) * u64::from(height);
        if pixels > self.max_pixels {
            return Err(PreprocessError::TooLarge {
                width,
                height,
                pixels,
                limit: self.max_pixels,
            });
        }
        Ok(())
    }

    /// Checks an image and reads its header: its size, and the memory decoding it will take.
    ///
    /// Nothing is decoded: PNG and JPEG headers give the size and pixel format, so a hostile file
    /// is refused (or its cost known) before any pixel buffer is allocated.
    pub fn inspect(&self, image: &ImageData) -> Result<ImageHeader, PreprocessError> {
        self.check(image)?;
        let (width, height, decoded) = match image {
            ImageData::Raw { width, height, .. } => (*width, *height, 0),
            ImageData::Encoded(bytes) => {
                let decoder = open_decoder(bytes)?;
                let (w, h) = decoder.dimensions();
                self.check_size(w, h)?;
                let pixels = u64::from(w) * u64::from(h);
                let native = u64::from(decoder.color_type().bytes_per_pixel());
                // The decoder's own buffer, its conversion to RGB8, and a rotated copy.
                let converted = if decoder.color_type() == image::ColorType::Rgb8 {
                    0
                } else {
                    3
                };
                (w, h, pixels * (native + converted + 3))
            }
        };
        let plan = self.plan(width, height)?;
        let tensor = 4 * self.tensor_len() as u64;
        Ok(ImageHeader {
            width,
            height,
            working_bytes: decoded + plan.working_bytes() + tensor,
        })
    }

    fn plan(&self, width: u32, height: u32) -> Result<CropPlan, PreprocessError> {
        let c = &self.config;
        CropPlan::new(width, height, c.shortest_edge, c.crop_size).ok_or_else(|| {
            PreprocessError::Decode(format!(
                "a {width}x{height} image resized to a shortest edge of {} is smaller than the {}x{} crop",
                c.shortest_edge, c.crop_size, c.crop_size
            ))
        })
    }

    /// Decodes (if needed) and transforms one frame into a `3 x S x S` tensor, channel-major.
    pub fn preprocess(&self, image: &ImageData) -> Result<Vec<f32>, PreprocessError> {
        self.check(image)?;
        match image {
            ImageData::Encoded(bytes) => {
                let rgb = self.decode(bytes)?;
                let (w, h) = rgb.dimensions();
                self.transform(w, h, rgb.as_raw())
            }
            ImageData::Raw { width, height, rgb } => self.transform(*width, *height, rgb),
        }
    }

    /// Decodes PNG or JPEG bytes to RGB8 with EXIF orientation applied.
    ///
    /// Truncated files are refused: a PNG decoder fails on them by itself, and a JPEG must end
    /// its last scan with an end-of-image marker (PIL's rule; a decoder would fill the rest grey).
    pub fn decode(&self, bytes: &[u8]) -> Result<image::RgbImage, PreprocessError> {
        let mut decoder = open_decoder(bytes)?;
        let (w, h) = decoder.dimensions();
        self.check_size(w, h)?;
        if is_jpeg(bytes) && !jpeg_is_complete(bytes) {
            return Err(PreprocessError::Decode(
                "JPEG data is truncated (no end-of-image marker after the last scan)".into(),
            ));
        }
        let orientation = decoder
            .orientation()
            .map_err(|e| PreprocessError::Decode(e.to_string()))?;
        let img = DynamicImage::from_decoder(decoder)
            .map_err(|e| PreprocessError::Decode(e.to_string()))?;
        let mut img = DynamicImage::ImageRgb8(img.into_rgb8());
        img.apply_orientation(orientation);
        Ok(img.into_rgb8())
    }

    /// Resizes, crops and normalises packed RGB8 pixels.
    fn transform(&self, width: u32, height: u32, rgb: &[u8]) -> Result<Vec<f32>, PreprocessError> {
        let cropped = self
            .plan(width, height)?
            .run(rgb)
            .map_err(PreprocessError::Decode)?;
        let crop = self.config.crop_size as usize;
        let plane = crop * crop;
        let mut out = vec![0.0f32; 3 * plane];
        let c = &self.config;
        let scale: [f32; 3] = std::array::from_fn(|k| c.rescale_factor / c.std[k]);
        let shift: [f32; 3] = std::array::from_fn(|k| c.mean[k] / c.std[k]);
        for (i, px) in cropped.chunks_exact(3).enumerate() {
            for k in 0..3 {
                out[k * plane + i] = f32::from(px[k]) * scale[k] - shift[k];
            }
        }
        Ok(out)
    }
}

/// What [`Preprocessor::inspect`] learns from an image's header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ImageHeader {
    /// Width in pixels (before EXIF orientation).
    pub width: u32,
    /// Height in pixels (before EXIF orientation).
    pub height: u32,
    /// Most bytes preprocessing it holds at once: decoded pixels and their converted copies, the
    /// resize's working images and the output tensor (raw frames: no decoding).
    pub working_bytes: u64,
}

/// A decoder for PNG or JPEG bytes, header read, no pixels decoded.
fn open_decoder(bytes: &[u8]) -> Result<impl ImageDecoder, PreprocessError> {
    let reader = ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| PreprocessError::Decode(e.to_string()))?;
    if !matches!(reader.format(), Some(ImageFormat::Png | ImageFormat::Jpeg)) {
        return Err(PreprocessError::UnsupportedFormat);
    }
    reader
        .into_decoder()
        .map_err(|e| PreprocessError::Decode(e.to_string()))
}

fn is_jpeg(bytes: &[u8]) -> bool {
    bytes.starts_with(&[0xff, 0xd8])
}

/// Whether an end-of-image marker (`FF D9`) follows the last start-of-scan marker (`FF DA`).
///
/// Entropy-coded data stuffs every `FF` byte with a `00`, so neither marker can occur inside a
/// scan; an embedded EXIF thumbnail's own markers come before the main image's scans.
fn jpeg_is_complete(bytes: &[u8]) -> bool {
    let marker = |m: u8| bytes.windows(2).rposition(|w| w == [0xff, m]);
    match (marker(0xda), marker(0xd9)) {
        (Some(sos), Some(eoi)) => eoi > sos,
        _ => false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pre() -> Preprocessor {
        Preprocessor::new(ImageConfig::default(), 10_000_000)
    }

    #[test]
    fn uniform_frame_normalises_to_the_expected_constant() {
        let (w, h) = (64, 48);
        let rgb: Vec<u8> = (0..w * h).flat_map(|_| [255u8, 0, 128]).collect();
        let t = pre()
            .preprocess(&ImageData::Raw {
                width: w,
                height: h,
                rgb,
            })
            .unwrap();
        assert_eq!(t.len(), 3 * 224 * 224);
        let c = ImageConfig::default();
        let expect = [
            (1.0 - c.mean[0]) / c.std[0],
            (0.0 - c.mean[1]) / c.std[1],
            (128.0 / 255.0 - c.mean[2]) / c.std[2],
        ];
        for (k, e) in expect.iter().enumerate() {
            let plane = &t[k * 224 * 224..(k + 1) * 224 * 224];
            assert!(plane.iter().all(|v| (v - e).abs() < 1e-4), "channel {k}");
        }
    }

    #[test]
    fn raw_frames_are_checked() {
        let p = pre();
        let wrong = ImageData::Raw {
            width: 4,
            height: 4,
            rgb: vec![0; 47],
        };
        assert_eq!(
            p.check(&wrong),
            Err(PreprocessError::WrongLength {
                width: 4,
                height: 4,
                expected: 48,
                actual: 47
            })
        );
        let zero = ImageData::Raw {
            width: 0,
            height: 4,
            rgb: vec![],
        };
        assert!(matches!(
            p.check(&zero),
            Err(PreprocessError::ZeroSize { .. })
        ));
        let small = Preprocessor::new(ImageConfig::default(), 100);
        let big = ImageData::Raw {
            width: 11,
            height: 10,
            rgb: vec![0; 330],
        };
        assert!(matches!(
            small.check(&big),
            Err(PreprocessError::TooLarge { pixels: 110, .. })
        ));
        assert_eq!(
            p.check(&ImageData::Encoded(vec![])),
            Err(PreprocessError::Empty)
        );
    }

    #[test]
    fn garbage_and_other_formats_are_refused() {
        let p = pre();
        let err = p.preprocess(&ImageData::Encoded(b"definitely not an image".to_vec()));
        assert_eq!(err, Err(PreprocessError::UnsupportedFormat));
        // A truncated PNG: valid signature, no data.
        let mut png = Vec::new();
        image::RgbImage::new(8, 8)
            .write_to(&mut Cursor::new(&mut png), ImageFormat::Png)
            .unwrap();
        png.truncate(30);
        assert!(matches!(
            p.preprocess(&ImageData::Encoded(png)),
            Err(PreprocessError::Decode(_))
        ));
    }

    #[test]
    fn huge_dimensions_are_refused_before_decoding() {
        // A PNG header claiming 100000 x 100000 pixels.
        let mut png = Vec::new();
        image::RgbImage::new(4, 4)
            .write_to(&mut Cursor::new(&mut png), ImageFormat::Png)
            .unwrap();
        png[16..20].copy_from_slice(&100_000u32.to_be_bytes());
        png[20..24].copy_from_slice(&100_000u32.to_be_bytes());
        let err = pre().preprocess(&ImageData::Encoded(png)).unwrap_err();
        assert!(
            matches!(
                err,
                PreprocessError::TooLarge { .. } | PreprocessError::Decode(_)
            ),
            "{err:?}"
        );
    }

    #[test]
    fn grey_rgba_and_rgb_encodings_agree() {
        // The same grey picture as L8, RGBA8 (alpha dropped) and RGB8 must give one tensor.
        let (w, h) = (50u32, 30u32);
        let grey =
            image::GrayImage::from_fn(w, h, |x, y| image::Luma([((x * 5 + y * 3) % 256) as u8]));
        let encode = |img: DynamicImage| {
            let mut buf = Vec::new();
            img.write_to(&mut Cursor::new(&mut buf), ImageFormat::Png)
                .unwrap();
            buf
        };
        let rgba = image::RgbaImage::from_fn(w, h, |x, y| {
            let v = grey.get_pixel(x, y)[0];
            image::Rgba([v, v, v, (x * 7 % 256) as u8])
        });
        let p = pre();
        let a = p
            .preprocess(&ImageData::Encoded(encode(DynamicImage::ImageLuma8(
                grey.clone(),
            ))))
            .unwrap();
        let b = p
            .preprocess(&ImageData::Encoded(encode(DynamicImage::ImageRgba8(rgba))))
            .unwrap();
        let raw: Vec<u8> = grey.pixels().flat_map(|p| [p[0]; 3]).collect();
        let c = p
            .preprocess(&ImageData::Raw {
                width: w,
                height: h,
                rgb: raw,
            })
            .unwrap();
        assert_eq!(a, b);
        assert_eq!(a, c);
    }
}
