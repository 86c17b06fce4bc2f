//! Image augmentation of training windows, OpenVLA/Octo style, **off by default**.
//!
//! The released VideoVLA code does not augment images: its only input perturbation is pixel
//! noise on the conditioning frame 0 (`noised_image_input`: σ = exp(N(−3, 0.5)), plus a 5 %
//! dropout of the image condition), which belongs to the trainer, not to the data pipeline. The
//! options here are those of OpenVLA's RLDS pipeline (`prismatic/vla/datasets/datasets.py`,
//! `image_augment_kwargs`): random resized crop (scale 0.9, ratio 1), brightness 0.2, contrast
//! and saturation [0.8, 1.2], hue 0.05, applied in that order.
//!
//! One set of parameters is drawn per **window** and applied to all of its frames: the video
//! target is a continuous clip, and a crop or colour that changed from frame to frame would be
//! motion the model is asked to predict. The parameters come from a [`SplitMix64`] seeded by the
//! loader's per-visit seed, so a window is reproducible for any worker count.
//!
//! Colour ops are torchvision's functional ops on float images in [0, 1]
//! (`adjust_brightness/contrast/saturation/hue`; checked against torchvision on reference
//! values in `tests/fixtures/augment`). The crop follows torchvision `RandomResizedCrop.get_params`
//! (area fraction in `scale`, log-uniform aspect ratio, 10 tries then a center crop) and resizes
//! back bilinearly (half-pixel centres, as `F.interpolate(align_corners=False)`).

use super::window::{Window, WindowSpec};
use crate::util::rng::SplitMix64;
use crate::{Error, Result};
use serde::{Deserialize, Serialize};

/// torchvision `rgb_to_grayscale` weights.
const GRAY: [f32; 3] = [0.2989, 0.587, 0.114];
/// Tries of `RandomResizedCrop.get_params` before its center-crop fallback.
const CROP_TRIES: usize = 10;

/// `random_resized_crop` parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CropConfig {
    /// Range of the crop's area as a fraction of the frame.
    pub scale: [f64; 2],
    /// Range of the crop's aspect ratio (w/h), sampled log-uniformly.
    pub ratio: [f64; 2],
}

/// Augmentation options (loader config field `augment`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AugmentConfig {
    /// Master switch (default false: windows are bit-identical to the un-augmented ones).
    pub enabled: bool,
    /// `None`: no crop.
    pub random_resized_crop: Option<CropConfig>,
    /// Brightness factor in [1-b, 1+b].
    pub brightness: Option<f64>,
    /// Contrast factor range.
    pub contrast: Option<[f64; 2]>,
    /// Saturation factor range.
    pub saturation: Option<[f64; 2]>,
    /// Hue shift in [-h, h] (fraction of the colour wheel, at most 0.5).
    pub hue: Option<f64>,
}

impl Default for AugmentConfig {
    /// OpenVLA's values, switched off.
    fn default() -> Self {
        Self {
            enabled: false,
            random_resized_crop: Some(CropConfig {
                scale: [0.9, 0.9],
                ratio: [1.0, 1.0],
            }),
            brightness: Some(0.2),
            contrast: Some([0.8, 1.2]),
            saturation: Some([0.8, 1.2]),
            hue: Some(0.05),
        }
    }
}

impl AugmentConfig {
    pub fn validate(&self) -> Result<()> {
        if let Some(c) = &self.random_resized_crop {
            if !(c.scale[0] > 0.0 && c.scale[0] <= c.scale[1] && c.scale[1] <= 1.0) {
                return Err(Error::field(
                    "augment.random_resized_crop.scale",
                    format!("{:?}", c.scale),
                    "0 < min <= max <= 1",
                ));
            }
            if !(c.ratio[0] > 0.0 && c.ratio[0] <= c.ratio[1]) {
                return Err(Error::field(
                    "augment.random_resized_crop.ratio",
                    format!("{:?}", c.ratio),
                    "0 < min <= max",
                ));
            }
        }
        if let Some(h) = self.hue {
            if !(0.0..=0.5).contains(&h) {
                return Err(Error::field("augment.hue", h, "in [0, 0.5]"));
            }
        }
        for (k, r) in [("contrast", self.contrast), ("saturation", self.saturation)] {
            if let Some(r) = r {
                if !(r[0] >= 0.0 && r[0] <= r[1]) {
                    return Err(Error::field(
                        format!("augment.{k}"),
                        format!("{r:?}"),
                        "0 <= min <= max",
                    ));
                }
            }
        }
        Ok(())
    }
}

/// Crop box in pixels of the (already resized) frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CropBox {
    pub top: usize,
    pub left: usize,
    pub height: usize,
    pub width: usize,
}

/// Parameters drawn for one window.
#[derive(Debug, Clone, PartialEq)]
pub struct AugmentParams {
    pub crop: Option<CropBox>,
    pub brightness: Option<f32>,
    pub contrast: Option<f32>,
    pub saturation: Option<f32>,
    pub hue: Option<f32>,
}

fn uniform(rng: &mut SplitMix64, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * rng.f64()
}

/// torchvision `RandomResizedCrop.get_params`.
pub fn crop_params(rng: &mut SplitMix64, h: usize, w: usize, c: &CropConfig) -> CropBox {
    let area = (h * w) as f64;
    let (lr0, lr1) = (c.ratio[0].ln(), c.ratio[1].ln());
    for _ in 0..CROP_TRIES {
        let target = area * uniform(rng, c.scale[0], c.scale[1]);
        let ar = uniform(rng, lr0, lr1).exp();
        let cw = (target * ar).sqrt().round() as usize;
        let ch = (target / ar).sqrt().round() as usize;
        if cw > 0 && cw <= w && ch > 0 && ch <= h {
            let top = rng.below(h - ch + 1);
            let left = rng.below(w - cw + 1);
            return CropBox {
                top,
                left,
                height: ch,
                width: cw,
            };
        }
    }
    // Fallback: the whole frame clamped to the ratio range, centred.
    let r = w as f64 / h as f64;
    let (ch, cw) = if r < c.ratio[0] {
        ((w as f64 / c.ratio[0]).round() as usize, w)
    } else if r > c.ratio[1] {
        (h, (h as f64 * c.ratio[1]).round() as usize)
    } else {
        (h, w)
    };
    CropBox {
        top: (h - ch) / 2,
        left: (w - cw) / 2,
        height: ch,
        width: cw,
    }
}

impl AugmentParams {
    /// Draws one window's parameters (`None` everywhere when augmentation is off).
    pub fn sample(cfg: &AugmentConfig, rng: &mut SplitMix64, h: usize, w: usize) -> Self {
        if !cfg.enabled {
            return Self {
                crop: None,
                brightness: None,
                contrast: None,
                saturation: None,
                hue: None,
            };
        }
        let crop = cfg
            .random_resized_crop
            .as_ref()
            .map(|c| crop_params(rng, h, w, c));
        let brightness = cfg
            .brightness
            .map(|b| uniform(rng, (1.0 - b).max(0.0), 1.0 + b) as f32);
        let contrast = cfg.contrast.map(|r| uniform(rng, r[0], r[1]) as f32);
        let saturation = cfg.saturation.map(|r| uniform(rng, r[0], r[1]) as f32);
        let hue = cfg.hue.map(|x| uniform(rng, -x, x) as f32);
        Self {
            crop,
            brightness,
            contrast,
            saturation,
            hue,
        }
    }

    pub fn is_identity(&self) -> bool {
        self.crop.is_none()
            && self.brightness.is_none()
            && self.contrast.is_none()
            && self.saturation.is_none()
            && self.hue.is_none()
    }
}

/// Bilinear resize of a CHW frame region to `(oh, ow)`, half-pixel centres, edge clamped.
fn crop_resize(src: &[f32], h: usize, w: usize, b: CropBox, oh: usize, ow: usize) -> Vec<f32> {
    let mut out = vec![0f32; 3 * oh * ow];
    let sy = b.height as f64 / oh as f64;
    let sx = b.width as f64 / ow as f64;
    let taps = |o: usize, s: f64, n: usize| -> (usize, usize, f32) {
        let p = ((o as f64 + 0.5) * s - 0.5).max(0.0);
        let i0 = (p.floor() as usize).min(n - 1);
        let i1 = (i0 + 1).min(n - 1);
        (i0, i1, (p - i0 as f64) as f32)
    };
    let xs: Vec<_> = (0..ow).map(|x| taps(x, sx, b.width)).collect();
    for oy in 0..oh {
        let (y0, y1, fy) = taps(oy, sy, b.height);
        for c in 0..3 {
            let plane = &src[c * h * w..(c + 1) * h * w];
            let r0 = &plane[(b.top + y0) * w + b.left..];
            let r1 = &plane[(b.top + y1) * w + b.left..];
            for (ox, &(x0, x1, fx)) in xs.iter().enumerate() {
                let top = r0[x0] + (r0[x1] - r0[x0]) * fx;
                let bot = r1[x0] + (r1[x1] - r1[x0]) * fx;
                out[(c * oh + oy) * ow + ox] = top + (bot - top) * fy;
            }
        }
    }
    out
}

/// torchvision `_blend`: `clamp(f·a + (1-f)·b, 0, 1)`.
fn blend(a: f32, b: f32, f: f32) -> f32 {
    (f * a + (1.0 - f) * b).clamp(0.0, 1.0)
}

fn gray(r: f32, g: f32, b: f32) -> f32 {
    GRAY[0] * r + GRAY[1] * g + GRAY[2] * b
}

/// torchvision `adjust_brightness` on a CHW frame in [0, 1].
pub fn adjust_brightness(px: &mut [f32], f: f32) {
    px.iter_mut().for_each(|x| *x = blend(*x, 0.0, f));
}

/// torchvision `adjust_contrast`: blend with the frame's mean grey level.
pub fn adjust_contrast(px: &mut [f32], n: usize, f: f32) {
    let mut sum = 0f64;
    for i in 0..n {
        sum += f64::from(gray(px[i], px[n + i], px[2 * n + i]));
    }
    let mean = (sum / n as f64) as f32;
    px.iter_mut().for_each(|x| *x = blend(*x, mean, f));
}

/// torchvision `adjust_saturation`: blend with the per-pixel grey level.
pub fn adjust_saturation(px: &mut [f32], n: usize, f: f32) {
    for i in 0..n {
        let g = gray(px[i], px[n + i], px[2 * n + i]);
        for c in 0..3 {
            px[c * n + i] = blend(px[c * n + i], g, f);
        }
    }
}

/// torchvision `adjust_hue` (`_rgb2hsv`, hue shift mod 1, `_hsv2rgb`).
pub fn adjust_hue(px: &mut [f32], n: usize, shift: f32) {
    for i in 0..n {
        let (r, g, b) = (px[i], px[n + i], px[2 * n + i]);
        let maxc = r.max(g).max(b);
        let minc = r.min(g).min(b);
        let eq = maxc == minc;
        let cr = maxc - minc;
        let s = cr / if eq { 1.0 } else { maxc };
        let d = if eq { 1.0 } else { cr };
        let (rc, gc, bc) = ((maxc - r) / d, (maxc - g) / d, (maxc - b) / d);
        let h = if maxc == r {
            bc - gc
        } else if maxc == g {
            2.0 + rc - bc
        } else {
            4.0 + gc - rc
        };
        // torch.fmod((h / 6 + 1), 1), then (h + shift) % 1 (Python modulo: non-negative).
        let h = (h / 6.0 + 1.0) % 1.0;
        let h = (h + shift).rem_euclid(1.0);
        let v = maxc;
        let hi = (h * 6.0).floor();
        let f = h * 6.0 - hi;
        let p = (v * (1.0 - s)).clamp(0.0, 1.0);
        let q = (v * (1.0 - s * f)).clamp(0.0, 1.0);
        let t = (v * (1.0 - s * (1.0 - f))).clamp(0.0, 1.0);
        let (r, g, b) = match (hi as i32).rem_euclid(6) {
            0 => (v, t, p),
            1 => (q, v, p),
            2 => (p, v, t),
            3 => (p, q, v),
            4 => (t, p, v),
            _ => (v, p, q),
        };
        px[i] = r;
        px[n + i] = g;
        px[2 * n + i] = b;
    }
}

/// Applies `p` to every frame of `frames` (`[F, 3, H, W]` in [-1, 1]) with the same parameters.
pub fn apply(frames: &mut [f32], spec: &WindowSpec, p: &AugmentParams) {
    if p.is_identity() {
        return;
    }
    let (h, w) = (spec.height, spec.width);
    let n = h * w;
    for frame in frames.chunks_exact_mut(3 * n) {
        // [-1, 1] -> [0, 1], the range torchvision's float ops expect.
        let mut px: Vec<f32> = frame.iter().map(|&x| (x + 1.0) * 0.5).collect();
        if let Some(b) = p.crop {
            px = crop_resize(&px, h, w, b, h, w);
        }
        if let Some(f) = p.brightness {
            adjust_brightness(&mut px, f);
        }
        if let Some(f) = p.contrast {
            adjust_contrast(&mut px, n, f);
        }
        if let Some(f) = p.saturation {
            adjust_saturation(&mut px, n, f);
        }
        if let Some(s) = p.hue {
            adjust_hue(&mut px, n, s);
        }
        for (o, x) in frame.iter_mut().zip(px) {
            *o = x * 2.0 - 1.0;
        }
    }
}

/// Salt separating the augmentation stream from the loader's start-step stream.
const AUGMENT_SALT: u64 = 0x6175_676d_656e_7421;

/// Augments the windows of one loader visit in place, drawing each window's parameters from
/// a generator seeded by the visit's seed (so results do not depend on worker timing).
pub fn augment_windows(windows: &mut [Window], spec: &WindowSpec, cfg: &AugmentConfig, seed: u64) {
    if !cfg.enabled {
        return;
    }
    let mut rng = SplitMix64::new(seed ^ AUGMENT_SALT);
    for w in windows {
        let p = AugmentParams::sample(cfg, &mut rng, spec.height, spec.width);
        // A window built without frames still draws its parameters: the stream stays the same.
        if !w.frames.is_empty() {
            apply(&mut w.frames, spec, &p);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(h: usize, w: usize, f: usize) -> WindowSpec {
        WindowSpec {
            num_frames: f,
            height: h,
            width: w,
            ..Default::default()
        }
    }

    fn frames(n: usize, seed: u64) -> Vec<f32> {
        let mut r = SplitMix64::new(seed);
        (0..n).map(|_| r.f64() as f32 * 2.0 - 1.0).collect()
    }

    #[test]
    fn off_is_identity_bit_for_bit() {
        let s = spec(8, 10, 5);
        let orig = frames(5 * 3 * 80, 1);
        let mut x = orig.clone();
        let cfg = AugmentConfig::default();
        assert!(!cfg.enabled);
        let mut rng = SplitMix64::new(3);
        let p = AugmentParams::sample(&cfg, &mut rng, 8, 10);
        apply(&mut x, &s, &p);
        assert_eq!(x, orig);
        // Crop of the whole frame with no jitter: bilinear at the same size is exact too.
        let p = AugmentParams {
            crop: Some(CropBox {
                top: 0,
                left: 0,
                height: 8,
                width: 10,
            }),
            brightness: Some(1.0),
            contrast: None,
            saturation: Some(1.0),
            hue: None,
        };
        let mut y = orig.clone();
        apply(&mut y, &s, &p);
        for (a, b) in y.iter().zip(&orig) {
            assert!((a - b).abs() < 1e-6);
        }
    }

    #[test]
    fn deterministic_per_seed_and_same_params_for_all_frames() {
        let cfg = AugmentConfig {
            enabled: true,
            ..Default::default()
        };
        let a = AugmentParams::sample(&cfg, &mut SplitMix64::new(11), 64, 64);
        assert_eq!(
            a,
            AugmentParams::sample(&cfg, &mut SplitMix64::new(11), 64, 64)
        );
        assert_ne!(
            a,
            AugmentParams::sample(&cfg, &mut SplitMix64::new(12), 64, 64)
        );
        // Two identical frames stay identical after augmentation (one parameter set).
        let s = spec(16, 16, 5);
        let f = frames(3 * 256, 5);
        let mut x: Vec<f32> = (0..5).flat_map(|_| f.clone()).collect();
        let p = AugmentParams::sample(&cfg, &mut SplitMix64::new(4), 16, 16);
        apply(&mut x, &s, &p);
        let n = 3 * 256;
        for k in 1..5 {
            assert_eq!(x[..n], x[k * n..(k + 1) * n]);
        }
        assert_ne!(x[..n], f[..]);
    }

    #[test]
    fn crop_geometry() {
        let c = CropConfig {
            scale: [0.9, 0.9],
            ratio: [1.0, 1.0],
        };
        for seed in 0..50 {
            let b = crop_params(&mut SplitMix64::new(seed), 256, 256, &c);
            // sqrt(0.9 * 256^2) = 242.86 -> 243, square, inside the frame.
            assert_eq!((b.height, b.width), (243, 243));
            assert!(b.top + b.height <= 256 && b.left + b.width <= 256);
        }
        let c = CropConfig {
            scale: [0.5, 0.95],
            ratio: [0.75, 4.0 / 3.0],
        };
        for seed in 0..50 {
            let b = crop_params(&mut SplitMix64::new(seed), 40, 60, &c);
            let area = (b.height * b.width) as f64 / 2400.0;
            assert!(b.top + b.height <= 40 && b.left + b.width <= 60, "{b:?}");
            assert!(area > 0.45 && area < 1.0, "{area}");
        }
        // A constant frame stays constant under any crop; a horizontal ramp keeps its slope
        // scaled by the crop width.
        let s = spec(4, 8, 1);
        let mut x: Vec<f32> = (0..3 * 32)
            .map(|i| (i % 8) as f32 / 7.0 * 2.0 - 1.0)
            .collect();
        let p = AugmentParams {
            crop: Some(CropBox {
                top: 1,
                left: 2,
                height: 2,
                width: 4,
            }),
            brightness: None,
            contrast: None,
            saturation: None,
            hue: None,
        };
        apply(&mut x, &s, &p);
        // Output x maps to source column 2 + ((x + 0.5) * 0.5 - 0.5) clamped at 0.
        for (ox, got) in x.iter().take(8).enumerate() {
            let src = ((ox as f64 + 0.5) * 0.5 - 0.5).clamp(0.0, 3.0) + 2.0;
            let want = (src / 7.0 * 2.0 - 1.0) as f32;
            assert!((got - want).abs() < 1e-6, "{ox}: {got} vs {want}");
        }
    }

    #[test]
    fn jitter_matches_torchvision() {
        let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures/augment/reference.json");
        let r: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
        let v = |x: &serde_json::Value| -> Vec<f32> {
            x.as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap() as f32)
                .collect()
        };
        let input = v(&r["input"]);
        let fac = |k: &str| r["factors"][k].as_f64().unwrap() as f32;
        let (f, hw) = (2usize, 20usize);
        let run = |op: &dyn Fn(&mut [f32])| -> Vec<f32> {
            let mut x = input.clone();
            for fr in x.chunks_exact_mut(3 * hw) {
                op(fr);
            }
            x
        };
        let cases: Vec<(&str, Vec<f32>)> = vec![
            (
                "brightness",
                run(&|x| adjust_brightness(x, fac("brightness"))),
            ),
            (
                "contrast",
                run(&|x| adjust_contrast(x, hw, fac("contrast"))),
            ),
            (
                "saturation",
                run(&|x| adjust_saturation(x, hw, fac("saturation"))),
            ),
            ("hue", run(&|x| adjust_hue(x, hw, fac("hue")))),
            ("hue_neg", run(&|x| adjust_hue(x, hw, fac("hue_neg")))),
            (
                "all",
                run(&|x| {
                    adjust_brightness(x, fac("brightness"));
                    adjust_contrast(x, hw, fac("contrast"));
                    adjust_saturation(x, hw, fac("saturation"));
                    adjust_hue(x, hw, fac("hue"));
                }),
            ),
        ];
        assert_eq!(input.len(), f * 3 * hw);
        for (k, got) in cases {
            let want = v(&r["outputs"][k]);
            let max = got
                .iter()
                .zip(&want)
                .map(|(a, b)| (a - b).abs())
                .fold(0f32, f32::max);
            assert!(max < 2e-6, "{k}: max |diff| {max}");
        }
    }
}
