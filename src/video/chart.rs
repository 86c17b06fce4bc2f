//! Charts drawn with `plotters` (bitmap backend, DejaVu Sans embedded through `ab_glyph`, so no
//! system font is needed): `loss.png` (training curves, validation as points, log-scale y) and the
//! evaluation's success-per-task bars with their intervals.

use crate::{Error, Result};
use image::{Rgb, RgbImage};
use plotters::prelude::*;
use std::path::Path;
use std::sync::Once;

const WIDTH: u32 = 900;
const HEIGHT: u32 = 520;
/// Font family name the charts register DejaVu Sans under.
const FONT: &str = "sans-serif";
/// A series with at most this many points is drawn with a marker on each (validation runs).
const MARKER_MAX_POINTS: usize = 40;

/// One curve: (x, y) points, drawn in `color`.
pub struct Series<'a> {
    pub label: &'a str,
    pub points: Vec<(f64, f64)>,
    pub color: Rgb<u8>,
}

pub const COLORS: [Rgb<u8>; 6] = [
    Rgb([31, 119, 180]),
    Rgb([255, 127, 14]),
    Rgb([44, 160, 44]),
    Rgb([214, 39, 40]),
    Rgb([148, 103, 189]),
    Rgb([23, 190, 207]),
];

fn rgb(c: Rgb<u8>) -> RGBColor {
    RGBColor(c.0[0], c.0[1], c.0[2])
}

fn register_font() {
    static FONT_ONCE: Once = Once::new();
    FONT_ONCE.call_once(|| {
        // The embedded DejaVu Sans is a valid TrueType file; failure would be a build defect.
        if plotters::style::register_font(FONT, FontStyle::Normal, dejavu::sans::regular()).is_err()
        {
            tracing::warn!("DejaVu Sans could not be registered: charts are drawn without text");
        }
    });
}

/// A tick label with at most three significant digits (a log axis's ticks are not round in f64).
fn fmt_tick(v: f64) -> String {
    if v == 0.0 {
        return "0".into();
    }
    if v.abs() >= 1e4 || v.abs() < 1e-2 {
        return format!("{v:.1e}");
    }
    let digits = (2 - v.abs().log10().floor() as i32).max(0) as usize;
    let s = format!("{v:.digits$}");
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    }
}

fn draw_err<E: std::fmt::Debug>(what: &str) -> impl FnOnce(E) -> Error + '_ {
    move |e| Error::msg(format!("drawing {what}: {e:?}"))
}

/// Finite, positive points of a series (a log axis cannot show the rest).
fn drawable(s: &Series) -> Vec<(f64, f64)> {
    s.points
        .iter()
        .copied()
        .filter(|(x, y)| x.is_finite() && y.is_finite() && *y > 0.0)
        .collect()
}

/// Renders the chart (y on a log10 scale; non-finite and non-positive values are dropped).
pub fn render(title: &str, xlabel: &str, series: &[Series]) -> Result<RgbImage> {
    register_font();
    let mut buf = vec![255u8; (WIDTH * HEIGHT * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (WIDTH, HEIGHT)).into_drawing_area();
        let pts: Vec<Vec<(f64, f64)>> = series.iter().map(drawable).collect();
        let all = pts.iter().flatten();
        let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        for &(x, y) in all {
            x0 = x0.min(x);
            x1 = x1.max(x);
            y0 = y0.min(y);
            y1 = y1.max(y);
        }
        if x0 > x1 {
            (x0, x1, y0, y1) = (0.0, 1.0, 0.1, 1.0);
        }
        if x1 <= x0 {
            x1 = x0 + 1.0;
        }
        if y1 <= y0 {
            (y0, y1) = (y0 / 2.0, y1 * 2.0);
        }
        let mut chart = ChartBuilder::on(&root)
            .caption(title, (FONT, 20))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(80)
            .build_cartesian_2d(x0..x1, (y0 / 1.2..y1 * 1.2).log_scale())
            .map_err(draw_err("the chart axes"))?;
        chart
            .configure_mesh()
            .x_desc(xlabel)
            .y_desc("loss (log scale)")
            .x_label_formatter(&|v| fmt_tick(*v))
            .y_label_formatter(&|v| fmt_tick(*v))
            .label_style((FONT, 13))
            .draw()
            .map_err(draw_err("the chart grid"))?;
        for (s, p) in series.iter().zip(&pts) {
            let color = rgb(s.color);
            let drawn = chart
                .draw_series(LineSeries::new(p.iter().copied(), color.stroke_width(2)))
                .map_err(draw_err("a curve"))?;
            drawn.label(s.label).legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(3))
            });
            if p.len() <= MARKER_MAX_POINTS {
                chart
                    .draw_series(p.iter().map(|&xy| Circle::new(xy, 4, color.filled())))
                    .map_err(draw_err("validation points"))?;
            }
        }
        if !series.is_empty() {
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperRight)
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK.mix(0.4))
                .label_font((FONT, 13))
                .draw()
                .map_err(draw_err("the legend"))?;
        }
        root.present().map_err(draw_err("the chart"))?;
    }
    RgbImage::from_raw(WIDTH, HEIGHT, buf).ok_or_else(|| Error::msg("chart buffer size"))
}

/// One bar of a success chart: a label, the success rate in [0, 1] and its interval.
pub struct Bar<'a> {
    pub label: &'a str,
    pub rate: f64,
    pub interval: (f64, f64),
}

/// Renders success rates as bars with interval whiskers (y in percent).
pub fn render_bars(title: &str, bars: &[Bar]) -> Result<RgbImage> {
    register_font();
    let mut buf = vec![255u8; (WIDTH * HEIGHT * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (WIDTH, HEIGHT)).into_drawing_area();
        let n = bars.len().max(1);
        let labels: Vec<String> = bars.iter().map(|b| b.label.to_string()).collect();
        let mut chart = ChartBuilder::on(&root)
            .caption(title, (FONT, 20))
            .margin(12)
            .x_label_area_size(60)
            .y_label_area_size(60)
            .build_cartesian_2d(0.0..n as f64, 0.0..100.0)
            .map_err(draw_err("the bar axes"))?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(0)
            .y_desc("success (%)")
            .label_style((FONT, 13))
            .draw()
            .map_err(draw_err("the bar grid"))?;
        for (i, b) in bars.iter().enumerate() {
            let x = i as f64;
            let color = rgb(COLORS[i % COLORS.len()]);
            chart
                .draw_series(std::iter::once(Rectangle::new(
                    [(x + 0.15, 0.0), (x + 0.85, 100.0 * b.rate)],
                    color.filled(),
                )))
                .map_err(draw_err("a bar"))?;
            let (lo, hi) = (100.0 * b.interval.0, 100.0 * b.interval.1);
            chart
                .draw_series(std::iter::once(PathElement::new(
                    vec![(x + 0.5, lo), (x + 0.5, hi)],
                    BLACK.stroke_width(2),
                )))
                .map_err(draw_err("an interval"))?;
            for y in [lo, hi] {
                chart
                    .draw_series(std::iter::once(PathElement::new(
                        vec![(x + 0.4, y), (x + 0.6, y)],
                        BLACK.stroke_width(2),
                    )))
                    .map_err(draw_err("an interval"))?;
            }
            chart
                .draw_series(std::iter::once(Text::new(
                    labels[i].clone(),
                    (x + 0.15, -4.0),
                    (FONT, 13).into_font(),
                )))
                .map_err(draw_err("a bar label"))?;
        }
        root.present().map_err(draw_err("the bar chart"))?;
    }
    RgbImage::from_raw(WIDTH, HEIGHT, buf).ok_or_else(|| Error::msg("chart buffer size"))
}

/// Renders and writes the chart atomically.
pub fn write(path: &Path, title: &str, xlabel: &str, series: &[Series]) -> Result<()> {
    let img = render(title, xlabel, series)?;
    crate::util::fs::write_atomic(path, &crate::video::png_bytes(&img)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn count(img: &RgbImage, c: Rgb<u8>) -> usize {
        img.pixels().filter(|p| **p == c).count()
    }

    #[test]
    fn curves_points_and_text_are_drawn() {
        let train = Series {
            label: "train",
            points: (0..50)
                .map(|i| (i as f64, 1.0 / (1.0 + i as f64)))
                .collect(),
            color: COLORS[0],
        };
        let val = Series {
            label: "val",
            points: vec![(10.0, 0.2), (40.0, 0.05)],
            color: COLORS[3],
        };
        let img = render("t", "step", &[train, val]).unwrap();
        assert!(count(&img, COLORS[0]) > 500, "curve pixels");
        // Validation markers are filled circles of radius 4: well over a line's pixels.
        assert!(count(&img, COLORS[3]) > 60, "validation points");
        let text = render("a title", "step", &[]).unwrap();
        let blank = render("", "", &[]).unwrap();
        let dark = |img: &RgbImage| img.pixels().filter(|p| p.0[0] < 100).count();
        assert!(dark(&text) > dark(&blank), "the title's glyphs are drawn");
    }

    #[test]
    fn ticks_have_three_significant_digits() {
        assert_eq!(fmt_tick(0.700_000_000_000_1), "0.7");
        assert_eq!(fmt_tick(0.300_000_000_000_04), "0.3");
        assert_eq!(fmt_tick(2.5), "2.5");
        assert_eq!(fmt_tick(1200.0), "1200");
        assert_eq!(fmt_tick(0.123_456), "0.123");
        assert_eq!(fmt_tick(0.001), "1.0e-3");
    }

    #[test]
    fn bars_are_as_tall_as_their_rate() {
        let bars = [
            Bar {
                label: "a",
                rate: 0.9,
                interval: (0.8, 0.95),
            },
            Bar {
                label: "b",
                rate: 0.1,
                interval: (0.05, 0.2),
            },
        ];
        let img = render_bars("success", &bars).unwrap();
        assert!(count(&img, COLORS[0]) > 5 * count(&img, COLORS[1]));
        assert!(count(&img, COLORS[1]) > 0);
    }
}
