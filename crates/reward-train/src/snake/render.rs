//! The camera: filled, rotated rectangles on a plain background, rasterised with tiny-skia.
//!
//! Frames are 64 x 64 RGB, the size the study rendered; the server resizes them to the model's
//! input. The camera sees exactly the arena, y up. A [`Renderer`] owns its pixmap so rendering
//! allocates nothing per frame.

use tiny_skia::{Color, FillRule, Paint, PathBuilder, Pixmap, Transform};

use super::world::{ARENA, Part};

/// Side of a rendered frame, in pixels.
pub const FRAME_SIZE: u32 = 64;
/// The plain background colour (white).
const BACKGROUND: [u8; 3] = [255, 255, 255];

/// A reusable rasteriser for frames of one size.
pub struct Renderer {
    pixmap: Pixmap,
    size: u32,
}

impl Default for Renderer {
    fn default() -> Self {
        Self::new(FRAME_SIZE)
    }
}

impl Renderer {
    /// A renderer of `size x size` frames.
    fn new(size: u32) -> Self {
        Self {
            pixmap: Pixmap::new(size, size).expect("non-zero frame size"),
            size,
        }
    }

    /// Side of the frames this renderer makes.
    pub fn size(&self) -> u32 {
        self.size
    }

    /// Draws `parts` and returns the frame as packed RGB rows.
    pub fn render(&mut self, parts: &[Part]) -> Vec<u8> {
        self.render_on(parts, BACKGROUND)
    }

    /// Draws `parts` on a plain `background` colour and returns packed RGB rows.
    pub(crate) fn render_on(&mut self, parts: &[Part], background: [u8; 3]) -> Vec<u8> {
        let [r, g, b] = background;
        self.pixmap.fill(Color::from_rgba8(r, g, b, 255));
        let scale = self.size as f32 / (2.0 * ARENA);
        let mut paint = Paint {
            anti_alias: true,
            ..Paint::default()
        };
        for part in parts {
            let [r, g, b] = part.color.map(|c| c.round().clamp(0.0, 255.0) as u8);
            paint.set_color_rgba8(r, g, b, 255);
            let (hl, hw) = (part.length / 2.0, part.width / 2.0);
            let Some(rect) = tiny_skia::Rect::from_ltrb(-hl, -hw, hl, hw) else {
                continue;
            };
            let path = PathBuilder::from_rect(rect);
            // World (y up, origin at centre) to pixels (y down, origin at top left).
            let transform = Transform::from_row(
                scale,
                0.0,
                0.0,
                -scale,
                self.size as f32 / 2.0,
                self.size as f32 / 2.0,
            )
            .pre_translate(part.x, part.y)
            .pre_rotate(part.angle.to_degrees());
            self.pixmap
                .fill_path(&path, &paint, FillRule::Winding, transform, None);
        }
        self.pixmap
            .data()
            .chunks_exact(4)
            .flat_map(|px| [px[0], px[1], px[2]])
            .collect()
    }
}

/// Writes an RGB frame as a PNG file.
pub fn save_png(path: &std::path::Path, size: u32, rgb: &[u8]) -> Result<(), image::ImageError> {
    image::save_buffer(path, rgb, size, size, image::ExtendedColorType::Rgb8)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn part(x: f32, y: f32, angle: f32, color: [f32; 3]) -> Part {
        Part {
            x,
            y,
            angle,
            length: 1.0,
            width: 0.36,
            color,
        }
    }

    fn pixel(frame: &[u8], x: u32, y: u32) -> [u8; 3] {
        let i = ((y * FRAME_SIZE + x) * 3) as usize;
        [frame[i], frame[i + 1], frame[i + 2]]
    }

    #[test]
    fn an_empty_scene_is_the_background() {
        let frame = Renderer::default().render(&[]);
        assert_eq!(frame.len(), 64 * 64 * 3);
        assert!(frame.chunks(3).all(|p| p == BACKGROUND));
    }

    #[test]
    fn parts_land_where_the_world_says_with_their_colour() {
        let mut r = Renderer::default();
        // A red bar at the centre and a blue one up and to the right (y up in the world).
        let frame = r.render(&[
            part(0.0, 0.0, 0.0, [255.0, 0.0, 0.0]),
            part(1.6, 1.6, 0.0, [0.0, 0.0, 255.0]),
        ]);
        assert_eq!(pixel(&frame, 32, 32), [255, 0, 0]);
        assert_eq!(pixel(&frame, 48, 16), [0, 0, 255]);
        assert_eq!(pixel(&frame, 48, 48), BACKGROUND);
        // Rotation by 90 degrees makes the bar vertical.
        let frame = r.render(&[part(
            0.0,
            0.0,
            std::f32::consts::FRAC_PI_2,
            [0.0, 255.0, 0.0],
        )]);
        assert_eq!(pixel(&frame, 32, 27), [0, 255, 0]);
        assert_eq!(pixel(&frame, 27, 32), BACKGROUND);
    }
}
