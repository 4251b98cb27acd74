//! Learning curves as PNG pictures, drawn with plotters into memory and written as PNG.
//!
//! plotters needs a font for its labels; DejaVu Sans ships in `assets/` (its licence beside it) so
//! plotting works on a bare machine.

use std::path::Path;
use std::sync::Once;

use plotters::prelude::*;
use plotters::style::{FontStyle, register_font};

/// Why a plot could not be written.
#[derive(Debug, thiserror::Error)]
#[error("cannot draw plot: {0}")]
pub struct PlotError(pub String);

/// One labelled series of (x, y) points.
#[derive(Debug, Clone)]
pub struct Curve {
    /// Legend text.
    pub label: String,
    /// The points, in x order.
    pub points: Vec<(f64, f64)>,
}

const WIDTH: u32 = 900;
const HEIGHT: u32 = 540;
/// Width of the legend column right of the plot, pixels.
const LEGEND_WIDTH: u32 = 200;

fn register_fonts() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        let font: &'static [u8] = include_bytes!("../../assets/DejaVuSans.ttf");
        let _ = register_font("sans-serif", FontStyle::Normal, font);
    });
}

/// Moving average over `window` points, so noisy episode returns read as a curve.
fn smooth(points: &[(f64, f64)], window: usize) -> Vec<(f64, f64)> {
    let w = window.max(1);
    points
        .iter()
        .enumerate()
        .map(|(i, &(x, _))| {
            let from = i.saturating_sub(w - 1);
            let ys = &points[from..=i];
            (x, ys.iter().map(|p| p.1).sum::<f64>() / ys.len() as f64)
        })
        .collect()
}

/// Draws `curves` (each smoothed over 10 points) into a PNG at `path`.
pub fn plot_curves(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    curves: &[Curve],
) -> Result<(), PlotError> {
    plot_curves_smoothed(path, title, x_label, y_label, curves, 10)
}

/// Draws `curves`, each smoothed over `window` points (1: as they are), into a PNG at `path`.
pub fn plot_curves_smoothed(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    curves: &[Curve],
    window: usize,
) -> Result<(), PlotError> {
    register_fonts();
    let all: Vec<(f64, f64)> = curves
        .iter()
        .flat_map(|c| c.points.iter().copied())
        .collect();
    if all.is_empty() {
        return Err(PlotError("nothing to plot".into()));
    }
    let (x0, x1) = all
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.0), b.max(p.0)));
    let (y0, y1) = all
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.1), b.max(p.1)));
    let pad = ((y1 - y0) * 0.05).max(1e-3);
    let mut buffer = vec![0u8; (WIDTH * HEIGHT * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buffer, (WIDTH, HEIGHT)).into_drawing_area();
        let e = |e: &dyn std::fmt::Display| PlotError(e.to_string());
        root.fill(&WHITE).map_err(|x| e(&x))?;
        // The legend gets its own column right of the plot, so it never covers the data.
        let (plot_area, legend_area) = root.split_horizontally(WIDTH - LEGEND_WIDTH);
        let mut chart = ChartBuilder::on(&plot_area)
            .caption(title, ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            // The x axis ends at the last step (or epoch) there is.
            .build_cartesian_2d(x0..x1.max(x0 + 1.0), (y0 - pad)..(y1 + pad))
            .map_err(|x| e(&x))?;
        // Steps and epochs are whole numbers: integer ticks, no "12500.0".
        let integer = |x: &f64| format!("{}", x.round() as i64);
        chart
            .configure_mesh()
            .x_desc(x_label)
            .y_desc(y_label)
            .x_label_formatter(&integer)
            .label_style(("sans-serif", 14))
            .draw()
            .map_err(|x| e(&x))?;
        for (i, curve) in curves.iter().enumerate() {
            let color = Palette99::pick(i).to_rgba();
            chart
                .draw_series(LineSeries::new(
                    smooth(&curve.points, window),
                    color.stroke_width(2),
                ))
                .map_err(|x| e(&x))?;
            let y = 60 + 24 * i as i32;
            legend_area
                .draw(&PathElement::new(
                    vec![(8, y), (30, y)],
                    color.stroke_width(3),
                ))
                .map_err(|x| e(&x))?;
            legend_area
                .draw(&Text::new(
                    curve.label.clone(),
                    (36, y - 8),
                    ("sans-serif", 14).into_font(),
                ))
                .map_err(|x| e(&x))?;
        }
        root.present().map_err(|x| e(&x))?;
    }
    image::save_buffer(path, &buffer, WIDTH, HEIGHT, image::ExtendedColorType::Rgb8)
        .map_err(|e| PlotError(e.to_string()))
}

/// Gap between grid cells, pixels.
const GAP: u32 = 8;

/// Draws square RGB frames (`frame_size` pixels a side, scaled up `scale` times, nearest
/// neighbour) in a grid with a title and row and column labels, into a PNG at `path`.
/// `cells[r][c]` is the frame of row `r`, column `c`; `None` leaves a cell blank.
pub fn frame_grid(
    path: &Path,
    title: &str,
    row_labels: &[String],
    col_labels: &[String],
    cells: &[Vec<Option<Vec<u8>>>],
    frame_size: u32,
    scale: u32,
) -> Result<(), PlotError> {
    register_fonts();
    let rows = cells.len() as u32;
    let cols = cells.iter().map(Vec::len).max().unwrap_or(0) as u32;
    if rows == 0 || cols == 0 {
        return Err(PlotError("no frames to draw".into()));
    }
    let cell = frame_size * scale;
    let left = if row_labels.iter().any(|l| !l.is_empty()) {
        170
    } else {
        GAP
    };
    let top = 34 + if col_labels.is_empty() { 0 } else { 22 };
    let (width, height) = (left + cols * (cell + GAP), top + rows * (cell + GAP));
    let mut buffer = vec![255u8; (width * height * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buffer, (width, height)).into_drawing_area();
        let e = |e: &dyn std::fmt::Display| PlotError(e.to_string());
        let font = |size| ("sans-serif", size).into_font().color(&BLACK);
        root.draw(&Text::new(title.to_string(), (GAP as i32, 8), font(20)))
            .map_err(|x| e(&x))?;
        for (c, label) in col_labels.iter().enumerate() {
            let x = (left + c as u32 * (cell + GAP)) as i32;
            root.draw(&Text::new(label.clone(), (x, 36), font(15)))
                .map_err(|x| e(&x))?;
        }
        for (r, label) in row_labels.iter().enumerate() {
            let y = (top + r as u32 * (cell + GAP) + cell / 2) as i32 - 8;
            root.draw(&Text::new(label.clone(), (GAP as i32, y), font(15)))
                .map_err(|x| e(&x))?;
        }
        root.present().map_err(|x| e(&x))?;
    }
    for (r, row) in cells.iter().enumerate() {
        for (c, frame) in row.iter().enumerate() {
            let (x0, y0) = (
                left + c as u32 * (cell + GAP),
                top + r as u32 * (cell + GAP),
            );
            // A light grey outline, in the gap around the cell, so white frames stand out.
            for i in 0..=cell + 1 {
                for (x, y) in [
                    (x0 - 1 + i, y0 - 1),
                    (x0 - 1 + i, y0 + cell),
                    (x0 - 1, y0 - 1 + i),
                    (x0 + cell, y0 - 1 + i),
                ] {
                    let dst = ((y * width + x) * 3) as usize;
                    buffer[dst..dst + 3].copy_from_slice(&[200, 200, 200]);
                }
            }
            let Some(frame) = frame else { continue };
            if frame.len() != (frame_size * frame_size * 3) as usize {
                return Err(PlotError(format!(
                    "frame ({r}, {c}) has {} bytes, not {frame_size}x{frame_size}x3",
                    frame.len()
                )));
            }
            for y in 0..cell {
                for x in 0..cell {
                    let src = (((y / scale) * frame_size + x / scale) * 3) as usize;
                    let dst = (((y0 + y) * width + x0 + x) * 3) as usize;
                    buffer[dst..dst + 3].copy_from_slice(&frame[src..src + 3]);
                }
            }
        }
    }
    image::save_buffer(path, &buffer, width, height, image::ExtendedColorType::Rgb8)
        .map_err(|e| PlotError(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn smoothing_averages_a_trailing_window() {
        let pts = [(0.0, 0.0), (1.0, 2.0), (2.0, 4.0), (3.0, 6.0)];
        let s = smooth(&pts, 2);
        assert_eq!(s, vec![(0.0, 0.0), (1.0, 1.0), (2.0, 3.0), (3.0, 5.0)]);
    }

    #[test]
    fn writes_a_png_with_the_curve() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("curve.png");
        let curve = Curve {
            label: "test".into(),
            points: (0..50).map(|i| (i as f64, (i as f64).sqrt())).collect(),
        };
        plot_curves(&path, "title", "x", "y", &[curve]).unwrap();
        let img = image::open(&path).unwrap().into_rgb8();
        assert_eq!(img.dimensions(), (WIDTH, HEIGHT));
        assert!(
            img.pixels().any(|p| p.0 != [255, 255, 255]),
            "the plot is blank"
        );
        assert!(plot_curves(&path, "t", "x", "y", &[]).is_err());
    }
    #[test]
    fn a_frame_grid_places_each_frame_in_its_cell() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("grid.png");
        let red = [200u8, 10, 10].repeat(4 * 4);
        let blue = [10u8, 10, 200].repeat(4 * 4);
        let cells = vec![
            vec![Some(red.clone()), Some(blue.clone())],
            vec![None, Some(red.clone())],
        ];
        let rows = vec!["row a".to_string(), "row b".to_string()];
        let cols = vec!["first".to_string(), "second".to_string()];
        frame_grid(&path, "grid", &rows, &cols, &cells, 4, 10).unwrap();
        let img = image::open(&path).unwrap().into_rgb8();
        let (left, top, cell) = (170, 56, 40 + GAP);
        assert_eq!(img.dimensions(), (left + 2 * cell, top + 2 * cell));
        assert_eq!(img.get_pixel(left + 20, top + 20).0, [200, 10, 10]);
        assert_eq!(img.get_pixel(left + cell + 39, top + 39).0, [10, 10, 200]);
        assert_eq!(img.get_pixel(left + 20, top + cell + 20).0, [255, 255, 255]);
        assert_eq!(
            img.get_pixel(left + cell + 5, top + cell + 5).0,
            [200, 10, 10]
        );
        // Labels are drawn: some dark pixels left of the frames.
        assert!((0..left).any(|x| (0..top + 2 * cell).any(|y| img.get_pixel(x, y).0[0] < 100)));
        assert!(frame_grid(&path, "t", &[], &[], &[], 4, 1).is_err());
        assert!(frame_grid(&path, "t", &[], &[], &[vec![Some(vec![0; 5])]], 4, 1).is_err());
    }
}
