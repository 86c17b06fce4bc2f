//! `loss.png`: a small line chart (log-scale y) of the training and validation losses, drawn
//! with the `image` crate and the 8x8 bitmap font of the contact sheets.

use super::metrics::{MetricsLog, TrainRecord, ValRecord};
use crate::video::draw_text;
use crate::Result;
use image::{Rgb, RgbImage};
use std::path::Path;

const WIDTH: u32 = 900;
const HEIGHT: u32 = 520;
const LEFT: u32 = 78;
const RIGHT: u32 = 150;
const TOP: u32 = 34;
const BOTTOM: u32 = 44;
const BG: Rgb<u8> = Rgb([255, 255, 255]);
const AXIS: Rgb<u8> = Rgb([40, 40, 40]);
const GRID: Rgb<u8> = Rgb([225, 225, 225]);
/// Horizontal/vertical grid lines.
const TICKS: u32 = 5;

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

fn line(img: &mut RgbImage, (x0, y0): (f64, f64), (x1, y1): (f64, f64), c: Rgb<u8>, thick: i64) {
    let n = ((x1 - x0).abs().max((y1 - y0).abs()).ceil() as usize).max(1);
    for i in 0..=n {
        let t = i as f64 / n as f64;
        let (x, y) = (x0 + (x1 - x0) * t, y0 + (y1 - y0) * t);
        for dx in 0..thick {
            for dy in 0..thick {
                let (px, py) = (x.round() as i64 + dx, y.round() as i64 + dy);
                if px >= 0 && py >= 0 && (px as u32) < img.width() && (py as u32) < img.height() {
                    img.put_pixel(px as u32, py as u32, c);
                }
            }
        }
    }
}

fn fmt_tick(v: f64) -> String {
    if v == 0.0 {
        "0".into()
    } else if v.abs() >= 1000.0 || v.abs() < 0.01 {
        format!("{v:.1e}")
    } else if v.abs() >= 10.0 {
        format!("{v:.0}")
    } else {
        format!("{v:.3}")
    }
}

/// Renders the chart (y on a log10 scale; non-positive values are dropped).
pub fn render(title: &str, xlabel: &str, series: &[Series]) -> RgbImage {
    let mut img = RgbImage::from_pixel(WIDTH, HEIGHT, BG);
    let pts: Vec<(f64, f64)> = series
        .iter()
        .flat_map(|s| s.points.iter().copied())
        .filter(|(x, y)| x.is_finite() && y.is_finite() && *y > 0.0)
        .collect();
    draw_text(&mut img, LEFT, 10, title, 2, AXIS);
    let (pw, ph) = (
        (WIDTH - LEFT - RIGHT) as f64,
        (HEIGHT - TOP - BOTTOM) as f64,
    );
    let (x0, y0) = (LEFT as f64, TOP as f64);
    if pts.is_empty() {
        draw_text(&mut img, LEFT, TOP + 20, "no data yet", 1, AXIS);
        return img;
    }
    let xmin = pts.iter().map(|p| p.0).fold(f64::INFINITY, f64::min);
    let mut xmax = pts.iter().map(|p| p.0).fold(f64::NEG_INFINITY, f64::max);
    if xmax <= xmin {
        xmax = xmin + 1.0;
    }
    let ly = |y: f64| y.log10();
    let ymin = pts.iter().map(|p| ly(p.1)).fold(f64::INFINITY, f64::min);
    let mut ymax = pts
        .iter()
        .map(|p| ly(p.1))
        .fold(f64::NEG_INFINITY, f64::max);
    if ymax - ymin < 1e-6 {
        ymax = ymin + 0.1;
    }
    let sx = |x: f64| x0 + (x - xmin) / (xmax - xmin) * pw;
    let sy = |y: f64| y0 + ph - (ly(y) - ymin) / (ymax - ymin) * ph;
    for i in 0..=TICKS {
        let f = i as f64 / TICKS as f64;
        let gy = y0 + ph - f * ph;
        let gx = x0 + f * pw;
        line(&mut img, (x0, gy), (x0 + pw, gy), GRID, 1);
        line(&mut img, (gx, y0), (gx, y0 + ph), GRID, 1);
        let yv = 10f64.powf(ymin + f * (ymax - ymin));
        let label = fmt_tick(yv);
        let w = label.len() as u32 * 8;
        draw_text(
            &mut img,
            LEFT.saturating_sub(w + 6),
            gy as u32 - 4,
            &label,
            1,
            AXIS,
        );
        let xv = xmin + f * (xmax - xmin);
        let label = format!("{}", xv.round() as i64);
        let w = label.len() as u32 * 8;
        draw_text(
            &mut img,
            (gx as u32).saturating_sub(w / 2),
            (y0 + ph) as u32 + 8,
            &label,
            1,
            AXIS,
        );
    }
    line(&mut img, (x0, y0), (x0, y0 + ph), AXIS, 2);
    line(&mut img, (x0, y0 + ph), (x0 + pw, y0 + ph), AXIS, 2);
    let xl = xlabel.len() as u32 * 8;
    draw_text(
        &mut img,
        LEFT + (pw as u32).saturating_sub(xl) / 2,
        HEIGHT - 16,
        xlabel,
        1,
        AXIS,
    );
    draw_text(&mut img, 4, TOP - 14, "loss (log)", 1, AXIS);
    for (k, s) in series.iter().enumerate() {
        let p: Vec<(f64, f64)> = s
            .points
            .iter()
            .copied()
            .filter(|(x, y)| x.is_finite() && y.is_finite() && *y > 0.0)
            .collect();
        for w in p.windows(2) {
            line(
                &mut img,
                (sx(w[0].0), sy(w[0].1)),
                (sx(w[1].0), sy(w[1].1)),
                s.color,
                2,
            );
        }
        if p.len() == 1 {
            line(
                &mut img,
                (sx(p[0].0), sy(p[0].1)),
                (sx(p[0].0), sy(p[0].1)),
                s.color,
                4,
            );
        }
        let ly = TOP + 10 + 18 * k as u32;
        let lx = WIDTH - RIGHT + 12;
        line(
            &mut img,
            (lx as f64, ly as f64 + 3.0),
            (lx as f64 + 18.0, ly as f64 + 3.0),
            s.color,
            3,
        );
        draw_text(&mut img, lx + 24, ly, s.label, 1, AXIS);
    }
    img
}

/// Renders and writes the chart atomically.
pub fn write(path: &Path, title: &str, xlabel: &str, series: &[Series]) -> Result<()> {
    let img = render(title, xlabel, series);
    crate::util::fs::write_atomic(path, &crate::video::png_bytes(&img)?)
}

/// `RUN_DIR/loss.png` from the run's `metrics.jsonl`.
pub fn write_run_plot(run_dir: &Path, log: &MetricsLog, name: &str) -> Result<()> {
    let (t, v) = log.read()?;
    let train = |f: fn(&TrainRecord) -> f64| t.iter().map(|r| (r.step as f64, f(r))).collect();
    let val = |f: fn(&ValRecord) -> Option<f64>| {
        v.iter()
            .filter_map(|r| f(r).map(|m| (r.step as f64, m)))
            .collect()
    };
    let series = [
        Series {
            label: "train total",
            points: train(|r| r.loss),
            color: COLORS[0],
        },
        Series {
            label: "train video",
            points: train(|r| r.video_loss),
            color: COLORS[1],
        },
        Series {
            label: "train action",
            points: train(|r| r.action_loss),
            color: COLORS[2],
        },
        Series {
            label: "val total",
            points: val(|r| Some(r.val_loss)),
            color: COLORS[3],
        },
        Series {
            label: "open-loop MSE",
            points: val(|r| r.open_loop_mse),
            color: COLORS[4],
        },
        Series {
            label: "mean-act MSE",
            points: val(|r| r.mean_action_mse),
            color: COLORS[5],
        },
    ];
    write(
        &run_dir.join("loss.png"),
        &format!("videovla train: {name}"),
        "optimizer step",
        &series,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn curve_pixels_are_drawn() {
        let s = Series {
            label: "train",
            points: (0..50)
                .map(|i| (i as f64, 1.0 / (1.0 + i as f64)))
                .collect(),
            color: COLORS[0],
        };
        let img = render("t", "step", &[s]);
        let blue = img.pixels().filter(|p| **p == COLORS[0]).count();
        assert!(blue > 500, "{blue} curve pixels");
        let empty = render("t", "step", &[]);
        assert_eq!(empty.width(), WIDTH);
    }
}
