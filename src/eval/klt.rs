//! Point tracking for the motion metric: Shi–Tomasi corners ("good features to track",
//! minimum eigenvalue of the gradient structure tensor) and pyramidal Lucas–Kanade optical flow
//! in Bouguet's formulation ("Pyramidal Implementation of the Lucas Kanade Feature Tracker",
//! the algorithm behind OpenCV's `calcOpticalFlowPyrLK`), with a forward–backward check.

/// A grayscale image with intensities in [0, 1].
#[derive(Debug, Clone, PartialEq)]
pub struct Gray {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

/// Gaussian-like 5-tap kernel of the pyramid downsampling (Burt & Adelson).
const PYR_KERNEL: [f32; 5] = [1.0 / 16.0, 4.0 / 16.0, 6.0 / 16.0, 4.0 / 16.0, 1.0 / 16.0];

impl Gray {
    pub fn new(width: usize, height: usize, data: Vec<f32>) -> Self {
        assert_eq!(data.len(), width * height, "Gray: data length");
        Self {
            width,
            height,
            data,
        }
    }

    /// Pixel with coordinates clamped to the border.
    #[inline]
    pub fn at(&self, x: isize, y: isize) -> f32 {
        let x = x.clamp(0, self.width as isize - 1) as usize;
        let y = y.clamp(0, self.height as isize - 1) as usize;
        self.data[y * self.width + x]
    }

    /// Bilinear sample (border clamped).
    #[inline]
    pub fn sample(&self, x: f32, y: f32) -> f32 {
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = (x - x0, y - y0);
        let (xi, yi) = (x0 as isize, y0 as isize);
        let a = self.at(xi, yi);
        let b = self.at(xi + 1, yi);
        let c = self.at(xi, yi + 1);
        let d = self.at(xi + 1, yi + 1);
        (a * (1.0 - fx) + b * fx) * (1.0 - fy) + (c * (1.0 - fx) + d * fx) * fy
    }

    /// Blur with [`PYR_KERNEL`] and keep every second pixel.
    pub fn downsample(&self) -> Gray {
        let (w, h) = (self.width, self.height);
        let (nw, nh) = (w.div_ceil(2), h.div_ceil(2));
        let mut tmp = vec![0f32; nw * h];
        for y in 0..h {
            for nx in 0..nw {
                let x = (2 * nx) as isize;
                tmp[y * nw + nx] = (0..5)
                    .map(|k| PYR_KERNEL[k] * self.at(x + k as isize - 2, y as isize))
                    .sum();
            }
        }
        let t = Gray::new(nw, h, tmp);
        let mut out = vec![0f32; nw * nh];
        for ny in 0..nh {
            let y = (2 * ny) as isize;
            for x in 0..nw {
                out[ny * nw + x] = (0..5)
                    .map(|k| PYR_KERNEL[k] * t.at(x as isize, y + k as isize - 2))
                    .sum();
            }
        }
        Gray::new(nw, nh, out)
    }

    /// Central-difference gradients (x, y).
    pub fn gradients(&self) -> (Gray, Gray) {
        let (w, h) = (self.width, self.height);
        let mut gx = vec![0f32; w * h];
        let mut gy = vec![0f32; w * h];
        for y in 0..h {
            for x in 0..w {
                let (xi, yi) = (x as isize, y as isize);
                gx[y * w + x] = 0.5 * (self.at(xi + 1, yi) - self.at(xi - 1, yi));
                gy[y * w + x] = 0.5 * (self.at(xi, yi + 1) - self.at(xi, yi - 1));
            }
        }
        (Gray::new(w, h, gx), Gray::new(w, h, gy))
    }
}

/// Shi–Tomasi detector settings (OpenCV `goodFeaturesToTrack` names).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CornerParams {
    pub max_corners: usize,
    /// Keep corners whose score is at least this fraction of the best one.
    pub quality_level: f32,
    /// Minimum distance between kept corners, pixels.
    pub min_distance: f32,
    /// Half-size of the structure-tensor window.
    pub block_radius: usize,
}

impl Default for CornerParams {
    fn default() -> Self {
        Self {
            max_corners: 400,
            quality_level: 0.01,
            min_distance: 5.0,
            block_radius: 2,
        }
    }
}

/// Strongest Shi–Tomasi corners, best first: the minimum eigenvalue of the summed structure
/// tensor over a `(2r+1)²` block, 3x3 non-maximum suppression, a quality threshold relative to
/// the best score, then greedy `min_distance` spacing. Corners within `border` px of the edge
/// are skipped.
pub fn good_features(img: &Gray, p: &CornerParams, border: usize) -> Vec<(f32, f32)> {
    let (w, h) = (img.width, img.height);
    let (gx, gy) = img.gradients();
    let r = p.block_radius as isize;
    let mut score = vec![0f32; w * h];
    let b = border.max(p.block_radius + 1);
    if w <= 2 * b || h <= 2 * b {
        return Vec::new();
    }
    for y in b..h - b {
        for x in b..w - b {
            let (mut a, mut bb, mut c) = (0f32, 0f32, 0f32);
            for dy in -r..=r {
                for dx in -r..=r {
                    let (ix, iy) = (x as isize + dx, y as isize + dy);
                    let (u, v) = (gx.at(ix, iy), gy.at(ix, iy));
                    a += u * u;
                    bb += u * v;
                    c += v * v;
                }
            }
            let half = 0.5 * (a + c);
            let d = (0.25 * (a - c) * (a - c) + bb * bb).sqrt();
            score[y * w + x] = half - d;
        }
    }
    let best = score.iter().cloned().fold(0f32, f32::max);
    if best <= 0.0 {
        return Vec::new();
    }
    let thresh = best * p.quality_level;
    let mut cand: Vec<(f32, usize, usize)> = Vec::new();
    for y in b..h - b {
        for x in b..w - b {
            let s = score[y * w + x];
            if s < thresh {
                continue;
            }
            let is_max = (-1isize..=1).all(|dy| {
                (-1isize..=1).all(|dx| {
                    let (nx, ny) = ((x as isize + dx) as usize, (y as isize + dy) as usize);
                    score[ny * w + nx] <= s
                })
            });
            if is_max {
                cand.push((s, x, y));
            }
        }
    }
    // Strongest first; ties broken by position so the result is deterministic.
    cand.sort_by(|a, b| b.0.total_cmp(&a.0).then((a.2, a.1).cmp(&(b.2, b.1))));
    let md2 = p.min_distance * p.min_distance;
    let mut out: Vec<(f32, f32)> = Vec::new();
    for (_, x, y) in cand {
        let (fx, fy) = (x as f32, y as f32);
        if out
            .iter()
            .all(|&(ox, oy)| (ox - fx).powi(2) + (oy - fy).powi(2) >= md2)
        {
            out.push((fx, fy));
            if out.len() >= p.max_corners {
                break;
            }
        }
    }
    out
}

/// Lucas–Kanade settings (OpenCV `calcOpticalFlowPyrLK` names).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LkParams {
    /// Half-size of the integration window ((2r+1)² pixels).
    pub win_radius: usize,
    /// Pyramid levels above the full-resolution image.
    pub max_level: usize,
    pub max_iters: usize,
    /// Stop iterating when the update is smaller than this (pixels).
    pub epsilon: f32,
    /// Lose a point whose window's minimum eigenvalue (per pixel) is below this.
    pub min_eig: f32,
    /// Lose a point whose forward–backward error exceeds this (pixels; <= 0 disables).
    pub fb_max_error: f32,
}

impl Default for LkParams {
    fn default() -> Self {
        Self {
            win_radius: 7,
            max_level: 3,
            max_iters: 30,
            epsilon: 0.01,
            min_eig: 1e-5,
            fb_max_error: 1.0,
        }
    }
}

/// An image pyramid with the gradients of every level.
#[derive(Debug, Clone)]
pub struct Pyramid {
    levels: Vec<Gray>,
    grads: Vec<(Gray, Gray)>,
}

/// A pyramid level must be at least this many integration windows wide and high: on smaller
/// levels the window is mostly border and coarse-to-fine estimates go wrong (measured: a 6 px
/// shift of a 128² texture tracked right for 141/142 corners with 3 levels, 8/142 with 4).
const MIN_LEVEL_WINDOWS: usize = 3;

impl Pyramid {
    /// Up to `max_level` halvings, stopping before a level narrower than
    /// [`MIN_LEVEL_WINDOWS`] windows of radius `win_radius`.
    pub fn new(img: &Gray, max_level: usize, win_radius: usize) -> Self {
        let min_side = MIN_LEVEL_WINDOWS * (2 * win_radius + 1);
        let mut levels = vec![img.clone()];
        for _ in 0..max_level {
            let last = levels.last().expect("level 0");
            if last.width.div_ceil(2) < min_side || last.height.div_ceil(2) < min_side {
                break;
            }
            levels.push(last.downsample());
        }
        let grads = levels.iter().map(Gray::gradients).collect();
        Self { levels, grads }
    }

    pub fn base(&self) -> &Gray {
        &self.levels[0]
    }
}

/// Tracks one point from `prev` to `next` (Bouguet's coarse-to-fine iteration); None when lost.
pub fn track_point(
    prev: &Pyramid,
    next: &Pyramid,
    p: (f32, f32),
    lk: &LkParams,
) -> Option<(f32, f32)> {
    let levels = prev.levels.len().min(next.levels.len());
    let r = lk.win_radius as isize;
    let n_win = ((2 * r + 1) * (2 * r + 1)) as f32;
    let (mut gx_, mut gy_) = (0f32, 0f32);
    let mut patch = Vec::with_capacity(((2 * r + 1) * (2 * r + 1)) as usize);
    for l in (0..levels).rev() {
        let s = (1u32 << l) as f32;
        let (px, py) = (p.0 / s, p.1 / s);
        let (i_img, (ix, iy)) = (&prev.levels[l], &prev.grads[l]);
        let j_img = &next.levels[l];
        patch.clear();
        let (mut a, mut b, mut c) = (0f32, 0f32, 0f32);
        for dy in -r..=r {
            for dx in -r..=r {
                let (x, y) = (px + dx as f32, py + dy as f32);
                let (u, v) = (ix.sample(x, y), iy.sample(x, y));
                patch.push((i_img.sample(x, y), u, v));
                a += u * u;
                b += u * v;
                c += v * v;
            }
        }
        let det = a * c - b * b;
        let min_eig = (0.5 * (a + c) - (0.25 * (a - c) * (a - c) + b * b).sqrt()) / n_win;
        let (mut vx, mut vy) = (0f32, 0f32);
        // As OpenCV's LKTrackerInvoker: an ill-conditioned window loses the point only at full
        // resolution; on a coarser level (texture blurred away) that level is skipped.
        let ill = min_eig < lk.min_eig || det.abs() < f32::EPSILON;
        if ill && l == 0 {
            return None;
        }
        for _ in 0..if ill { 0 } else { lk.max_iters } {
            let (mut bx, mut by) = (0f32, 0f32);
            let mut k = 0;
            for dy in -r..=r {
                for dx in -r..=r {
                    let (iv, u, v) = patch[k];
                    k += 1;
                    let jv = j_img.sample(px + gx_ + vx + dx as f32, py + gy_ + vy + dy as f32);
                    let diff = iv - jv;
                    bx += diff * u;
                    by += diff * v;
                }
            }
            let ex = (c * bx - b * by) / det;
            let ey = (a * by - b * bx) / det;
            vx += ex;
            vy += ey;
            if ex * ex + ey * ey < lk.epsilon * lk.epsilon {
                break;
            }
        }
        if !(vx.is_finite() && vy.is_finite()) {
            return None;
        }
        if l > 0 {
            gx_ = 2.0 * (gx_ + vx);
            gy_ = 2.0 * (gy_ + vy);
        } else {
            gx_ += vx;
            gy_ += vy;
        }
    }
    let q = (p.0 + gx_, p.1 + gy_);
    let base = next.base();
    let inside = q.0 >= 0.0
        && q.1 >= 0.0
        && q.0 <= (base.width - 1) as f32
        && q.1 <= (base.height - 1) as f32;
    inside.then_some(q)
}

/// Tracks points across two frames with the forward–backward check.
pub fn track(
    prev: &Pyramid,
    next: &Pyramid,
    pts: &[(f32, f32)],
    lk: &LkParams,
) -> Vec<Option<(f32, f32)>> {
    pts.iter()
        .map(|&p| {
            let q = track_point(prev, next, p, lk)?;
            if lk.fb_max_error > 0.0 {
                let back = track_point(next, prev, q, lk)?;
                let e = ((back.0 - p.0).powi(2) + (back.1 - p.1).powi(2)).sqrt();
                if e > lk.fb_max_error {
                    return None;
                }
            }
            Some(q)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A smooth, aperiodic texture evaluated at real coordinates (so shifts are exact).
    fn texture(x: f32, y: f32) -> f32 {
        let v = (0.31 * x + 0.17 * y).sin() * (0.23 * y - 0.11 * x).cos()
            + 0.5 * (0.07 * x * 1.3 + 0.19 * y).sin()
            + 0.3 * (0.41 * x - 0.29 * y).cos();
        0.5 + 0.25 * v
    }

    fn image(w: usize, h: usize, shift: (f32, f32)) -> Gray {
        let data = (0..h)
            .flat_map(|y| (0..w).map(move |x| texture(x as f32 - shift.0, y as f32 - shift.1)))
            .collect();
        Gray::new(w, h, data)
    }

    #[test]
    fn lk_recovers_a_known_translation() {
        let lk = LkParams::default();
        // Shifts stay below the texture's shortest period (12.5 px along (0.41, -0.29)): a
        // shift of one period, e.g. (-11, 7.5), is locally ambiguous for any LK tracker.
        for shift in [(1.5f32, -2.25f32), (6.3, 4.1), (-4.5, 3.5)] {
            let a = Pyramid::new(&image(256, 256, (0.0, 0.0)), lk.max_level, lk.win_radius);
            let b = Pyramid::new(&image(256, 256, shift), lk.max_level, lk.win_radius);
            let pts = good_features(a.base(), &CornerParams::default(), 20);
            assert!(pts.len() >= 20, "only {} corners", pts.len());
            let out = track(&a, &b, &pts, &lk);
            let ok: Vec<_> = pts
                .iter()
                .zip(&out)
                .filter_map(|(p, q)| q.map(|q| (p, q)))
                .collect();
            assert!(
                ok.len() * 10 >= pts.len() * 9,
                "{shift:?}: {} of {} tracked",
                ok.len(),
                pts.len()
            );
            for (p, q) in ok {
                let (dx, dy) = (q.0 - p.0, q.1 - p.1);
                assert!(
                    (dx - shift.0).abs() < 0.05 && (dy - shift.1).abs() < 0.05,
                    "{shift:?}: {p:?} -> {q:?}"
                );
            }
        }
    }

    #[test]
    fn flat_regions_have_no_corners_and_lose_points() {
        let flat = Gray::new(64, 64, vec![0.5; 64 * 64]);
        assert!(good_features(&flat, &CornerParams::default(), 8).is_empty());
        let p = Pyramid::new(&flat, 2, 7);
        assert_eq!(
            track(&p, &p, &[(32.0, 32.0)], &LkParams::default()),
            vec![None]
        );
    }

    #[test]
    fn corners_respect_spacing_and_limit() {
        let img = image(96, 96, (0.0, 0.0));
        let c = CornerParams {
            max_corners: 10,
            min_distance: 12.0,
            ..Default::default()
        };
        let pts = good_features(&img, &c, 8);
        assert!(!pts.is_empty() && pts.len() <= 10);
        for (i, a) in pts.iter().enumerate() {
            for b in &pts[i + 1..] {
                assert!((a.0 - b.0).hypot(a.1 - b.1) >= 12.0);
            }
        }
    }
}
