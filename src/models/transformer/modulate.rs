//! The adaLN modulation, the gated residual and the Linear bias of the DiT blocks as
//! differentiable CPU ops.
//!
//! `modulate`: `x·(1 + scale) + shift`; `gate_add`: `h + a·gate`; both with `[B, G, D]`
//! modulation broadcast over the tokens of each group: G = 1 (diffusers), or G = 2 where the
//! tokens from `split` on (the action tokens under asynchronous noising) take the second row.
//! As candle ops each is three or four passes over `[B, N, D]` plus, in the backward, the
//! sum over tokens of the broadcast operands (a single-threaded strided reduction in candle);
//! here one pass forward and one backward, the token sums taken over fixed chunks in a fixed
//! order (f64), so gradients are bitwise reproducible run to run. Other devices keep the
//! candle ops.

use super::fused::fused_enabled;
use crate::util::cpu::{f32_slice, f32_vec};
use crate::Result;
use candle_core::{CpuStorage, CustomOp3, DType, Layout, Shape, Tensor};
use rayon::prelude::*;

/// The op's name in errors.
const OP: &str = "modulate";
/// Tokens per parallel work item (and per partial sum of the modulation gradients).
const TOKEN_CHUNK: usize = 64;

/// Per-group modulation rows `[B, G, D]` and the first token of group 1 (G = 2).
#[derive(Debug, Clone)]
pub struct GroupMod {
    pub rows: Tensor,
    pub split: Option<usize>,
}

impl GroupMod {
    /// One row `[B, D]` for every token.
    pub fn single(row: &Tensor) -> Result<Self> {
        Ok(Self {
            rows: row.unsqueeze(1)?,
            split: None,
        })
    }

    /// `first` `[B, D]` for tokens `< split`, `second` for the rest.
    pub fn split(first: &Tensor, second: &Tensor, split: usize) -> Result<Self> {
        Ok(Self {
            rows: Tensor::stack(&[first, second], 1)?,
            split: Some(split),
        })
    }

    /// The modulation broadcast to `[B, N, D]` (the candle path).
    fn expand(&self, n: usize) -> Result<Tensor> {
        let (b, _, d) = self.rows.dims3()?;
        Ok(match self.split {
            None => self.rows.broadcast_as((b, n, d))?,
            Some(s) => Tensor::cat(
                &[
                    self.rows.narrow(1, 0, 1)?.broadcast_as((b, s, d))?,
                    self.rows.narrow(1, 1, 1)?.broadcast_as((b, n - s, d))?,
                ],
                1,
            )?,
        })
    }

    /// Checks the split against `n` tokens.
    fn check(&self, n: usize) -> Result<()> {
        match self.split {
            Some(s) if s > n => Err(crate::Error::msg(format!(
                "modulate: group split at token {s} of {n}"
            ))),
            _ => Ok(()),
        }
    }
}

/// Which op: `x·(1 + p) + q` or `x + y·p` (p, q the group rows).
#[derive(Clone, Copy, PartialEq)]
enum Kind {
    Modulate,
    GateAdd,
}

/// The op over `(u, v, w)`: Modulate (x, shift, scale) or GateAdd (h, a, gate).
struct GroupOp {
    kind: Kind,
    split: Option<usize>,
}

impl GroupOp {
    /// The group of token `n`.
    fn group(&self, n: usize) -> usize {
        usize::from(self.split.is_some_and(|s| n >= s))
    }

    /// (B, N, D, G) of the operands, checked.
    fn dims(&self, u: &Shape, v: &Shape, w: &Shape) -> candle_core::Result<[usize; 4]> {
        let (b, n, d) = u.dims3()?;
        let g = if self.split.is_some() { 2 } else { 1 };
        let (mods, other) = match self.kind {
            Kind::Modulate => ([v, w], None),
            Kind::GateAdd => ([w, w], Some(v)),
        };
        let bad = mods.iter().any(|m| m.dims() != [b, g, d])
            || other.is_some_and(|o| o.dims() != [b, n, d]);
        if bad {
            candle_core::bail!("modulate: operands {u:?}, {v:?}, {w:?} for {g} group(s)");
        }
        Ok([b, n, d, g])
    }
}

impl CustomOp3 for GroupOp {
    fn name(&self) -> &'static str {
        match self.kind {
            Kind::Modulate => "videovla-modulate",
            Kind::GateAdd => "videovla-gate-add",
        }
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let [_, n, d, g] = self.dims(l1.shape(), l2.shape(), l3.shape())?;
        let (u, v, w) = (
            f32_slice(s1, l1, OP, "u")?,
            f32_slice(s2, l2, OP, "v")?,
            f32_slice(s3, l3, OP, "w")?,
        );
        let mut out = vec![0f32; u.len()];
        out.par_chunks_mut(d)
            .zip(u.par_chunks(d))
            .enumerate()
            .for_each(|(row, (o, ur))| {
                let (bi, tok) = (row / n, row % n);
                let m = (bi * g + self.group(tok)) * d;
                match self.kind {
                    Kind::Modulate => {
                        let (shift, scale) = (&v[m..m + d], &w[m..m + d]);
                        for j in 0..d {
                            o[j] = ur[j] * (1.0 + scale[j]) + shift[j];
                        }
                    }
                    Kind::GateAdd => {
                        let (a, gate) = (&v[row * d..(row + 1) * d], &w[m..m + d]);
                        for j in 0..d {
                            o[j] = ur[j] + a[j] * gate[j];
                        }
                    }
                }
            });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        u: &Tensor,
        v: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        dy: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let [b, n, d, g] = self.dims(u.shape(), v.shape(), w.shape())?;
        let gs = f32_vec(dy)?;
        // Modulate: dx = dy·(1 + scale), dshift = Σ dy, dscale = Σ dy·x.
        // GateAdd: dh = dy, da = dy·gate, dgate = Σ dy·a.
        let (us, vs, ws) = (f32_vec(u)?, f32_vec(v)?, f32_vec(w)?);
        let (mods, other) = match self.kind {
            Kind::Modulate => (&ws, &us),
            Kind::GateAdd => (&ws, &vs),
        };
        let mut dfull = vec![0f32; b * n * d];
        // Partial sums per (batch, token chunk): [Σ dy, Σ dy·other] over the chunk's tokens,
        // each [G, D] (a chunk may straddle the split); collected in order.
        let partials: Vec<(usize, Vec<f64>, Vec<f64>)> = dfull
            .par_chunks_mut((n * d).max(1))
            .enumerate()
            .flat_map(|(bi, db)| {
                db.par_chunks_mut(TOKEN_CHUNK * d)
                    .enumerate()
                    .map(move |(c, dc)| (bi, c * TOKEN_CHUNK, dc))
            })
            .map(|(bi, t0, dc)| {
                let (mut s0, mut s1) = (vec![0f64; g * d], vec![0f64; g * d]);
                for (i, dr) in dc.chunks_exact_mut(d).enumerate() {
                    let tok = t0 + i;
                    let row = (bi * n + tok) * d;
                    let grp = self.group(tok);
                    let m = (bi * g + grp) * d;
                    let (gr, orow, mrow) =
                        (&gs[row..row + d], &other[row..row + d], &mods[m..m + d]);
                    let (a0, a1) = (
                        &mut s0[grp * d..(grp + 1) * d],
                        &mut s1[grp * d..(grp + 1) * d],
                    );
                    for j in 0..d {
                        dr[j] = match self.kind {
                            Kind::Modulate => gr[j] * (1.0 + mrow[j]),
                            Kind::GateAdd => gr[j] * mrow[j],
                        };
                        a0[j] += f64::from(gr[j]);
                        a1[j] += f64::from(gr[j] * orow[j]);
                    }
                }
                (bi, s0, s1)
            })
            .collect();
        let (mut sum_g, mut sum_go) = (vec![0f64; b * g * d], vec![0f64; b * g * d]);
        for (bi, p0, p1) in &partials {
            let at = bi * g * d;
            for k in 0..g * d {
                sum_g[at + k] += p0[k];
                sum_go[at + k] += p1[k];
            }
        }
        let dev = u.device();
        let narrow = |x: Vec<f64>| -> candle_core::Result<Tensor> {
            let v: Vec<f32> = x.into_iter().map(|x| x as f32).collect();
            Tensor::from_vec(v, (b, g, d), dev)
        };
        let full = Tensor::from_vec(dfull, (b, n, d), dev)?;
        Ok(match self.kind {
            Kind::Modulate => (Some(full), Some(narrow(sum_g)?), Some(narrow(sum_go)?)),
            Kind::GateAdd => (Some(dy.clone()), Some(full), Some(narrow(sum_go)?)),
        })
    }
}

/// Whether the fused ops serve these operands (CPU f32, fused kernels on).
fn fused(ts: &[&Tensor]) -> bool {
    fused_enabled()
        && ts
            .iter()
            .all(|t| t.device().is_cpu() && t.dtype() == DType::F32)
}

/// `x·(1 + scale) + shift` with `[B, G, D]` rows (`CogVideoXLayerNormZero`, `AdaLayerNorm`).
pub fn modulate(x: &Tensor, shift: &GroupMod, scale: &GroupMod) -> Result<Tensor> {
    shift.check(x.dim(1)?)?;
    if fused(&[x, &shift.rows, &scale.rows]) && shift.split == scale.split {
        let op = GroupOp {
            kind: Kind::Modulate,
            split: shift.split,
        };
        let c = |t: &Tensor| t.contiguous();
        return Ok(c(x)?.apply_op3(&c(&shift.rows)?, &c(&scale.rows)?, op)?);
    }
    let n = x.dim(1)?;
    let scale = (scale.expand(n)? + 1.0)?;
    Ok(x.broadcast_mul(&scale)?.broadcast_add(&shift.expand(n)?)?)
}

/// `h + a·gate` with `[B, G, D]` gate rows (the blocks' gated residuals).
pub fn gate_add(h: &Tensor, a: &Tensor, gate: &GroupMod) -> Result<Tensor> {
    gate.check(h.dim(1)?)?;
    if fused(&[h, a, &gate.rows]) {
        let op = GroupOp {
            kind: Kind::GateAdd,
            split: gate.split,
        };
        let c = |t: &Tensor| t.contiguous();
        return Ok(c(h)?.apply_op3(&c(a)?, &c(&gate.rows)?, op)?);
    }
    let n = h.dim(1)?;
    Ok((h + a.broadcast_mul(&gate.expand(n)?)?)?)
}

/// `y + bias` over rows of `D`: the Linear layers' bias, whose candle backward is a strided sum
/// over every token.
struct BiasAdd;

impl candle_core::CustomOp2 for BiasAdd {
    fn name(&self) -> &'static str {
        "videovla-bias-add"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (y, bias) = (
            f32_slice(s1, l1, OP, "input")?,
            f32_slice(s2, l2, OP, "bias")?,
        );
        let d = bias.len();
        if l1.shape().dims().last() != Some(&d) {
            candle_core::bail!(
                "bias add: input {:?} with bias {:?}",
                l1.shape(),
                l2.shape()
            );
        }
        let mut out = vec![0f32; y.len()];
        out.par_chunks_mut(d * TOKEN_CHUNK)
            .zip(y.par_chunks(d * TOKEN_CHUNK))
            .for_each(|(o, yc)| {
                for (or, yr) in o.chunks_exact_mut(d).zip(yc.chunks_exact(d)) {
                    for j in 0..d {
                        or[j] = yr[j] + bias[j];
                    }
                }
            });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        _y: &Tensor,
        bias: &Tensor,
        _res: &Tensor,
        dy: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let d = bias.elem_count();
        let gs = f32_vec(dy)?;
        let partials: Vec<Vec<f64>> = gs
            .par_chunks(d * TOKEN_CHUNK)
            .map(|gc| {
                let mut acc = vec![0f64; d];
                for gr in gc.chunks_exact(d) {
                    acc.iter_mut()
                        .zip(gr)
                        .for_each(|(a, &g)| *a += f64::from(g));
                }
                acc
            })
            .collect();
        let mut db = vec![0f64; d];
        for p in &partials {
            db.iter_mut().zip(p).for_each(|(a, b)| *a += b);
        }
        let db: Vec<f32> = db.into_iter().map(|x| x as f32).collect();
        Ok((
            Some(dy.clone()),
            Some(Tensor::from_vec(db, d, bias.device())?),
        ))
    }
}

/// `y + bias` with `bias` `[D]` broadcast over the leading dims of `y` (a Linear layer's bias).
pub fn bias_add(y: &Tensor, bias: &Tensor) -> Result<Tensor> {
    if fused(&[y, bias]) && bias.rank() == 1 {
        return Ok(y.contiguous()?.apply_op2(&bias.contiguous()?, BiasAdd)?);
    }
    Ok(y.broadcast_add(bias)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::{rel_l2, seeded_randn};
    use candle_core::Var;

    fn check(b: usize, n: usize, d: usize, split: Option<usize>) {
        let var =
            |i: u64, shape: &[usize]| Var::from_tensor(&seeded_randn(i, 0.0, 1.0, shape)).unwrap();
        let g = if split.is_some() { 2 } else { 1 };
        let x = var(1, &[b, n, d]);
        let (shift, scale, gate) = (var(3, &[b, g, d]), var(4, &[b, g, d]), var(5, &[b, g, d]));
        let up = seeded_randn(6, 0.0, 1.0, &[b, n, d][..]);
        let gm = |t: &Var| GroupMod {
            rows: t.as_tensor().clone(),
            split,
        };
        let (sh, sc, ga) = (gm(&shift), gm(&scale), gm(&gate));
        // y = x + modulate(x)·gate exercises both ops and both gradient paths into x.
        let fused_out = gate_add(
            x.as_tensor(),
            &modulate(x.as_tensor(), &sh, &sc).unwrap(),
            &ga,
        )
        .unwrap();
        // The candle graph, with the group rows broadcast explicitly.
        let want_mod = {
            let full_sc = (sc.expand(n).unwrap() + 1.0).unwrap();
            ((x.as_tensor() * full_sc).unwrap() + sh.expand(n).unwrap()).unwrap()
        };
        let want_out = (x.as_tensor() + (want_mod * ga.expand(n).unwrap()).unwrap()).unwrap();
        assert_eq!(
            crate::test_util::max_abs_diff(&fused_out, &want_out),
            0.0,
            "the forward is the same float ops in the same order"
        );
        let grads = |y: &Tensor| (y * &up).unwrap().sum_all().unwrap().backward().unwrap();
        let (gf, gw) = (grads(&fused_out), grads(&want_out));
        for (name, t) in [
            ("x", &x),
            ("shift", &shift),
            ("scale", &scale),
            ("gate", &gate),
        ] {
            let e = rel_l2(
                gf.get(t.as_tensor()).unwrap(),
                gw.get(t.as_tensor()).unwrap(),
            );
            assert!(
                e <= 1e-6,
                "b {b} n {n} d {d} split {split:?}: d{name} rel-L2 {e}"
            );
        }
    }

    #[test]
    fn fused_modulate_and_gate_match_candle_ops() {
        // More tokens than a chunk, several batches, a split off the chunk boundaries.
        check(3, 2 * TOKEN_CHUNK + 7, 13, None);
        check(2, 2 * TOKEN_CHUNK + 7, 13, Some(TOKEN_CHUNK + 5));
        check(1, 5, 8, Some(5));
        check(2, 1, 4, None);
    }

    #[test]
    fn fused_bias_add_matches_candle_ops() {
        let y = Var::from_tensor(&seeded_randn(
            1,
            0.0,
            1.0,
            &[2, 2 * TOKEN_CHUNK + 3, 11][..],
        ))
        .unwrap();
        let b = Var::from_tensor(&seeded_randn(2, 0.0, 1.0, &[11][..])).unwrap();
        let up = seeded_randn(3, 0.0, 1.0, y.dims());
        let run = |out: Tensor| {
            let g = (&out * &up).unwrap().sum_all().unwrap().backward().unwrap();
            (out, g)
        };
        let (fo, fg) = run(bias_add(y.as_tensor(), b.as_tensor()).unwrap());
        let (wo, wg) = run(y.as_tensor().broadcast_add(b.as_tensor()).unwrap());
        assert_eq!(crate::test_util::max_abs_diff(&fo, &wo), 0.0);
        for t in [&y, &b] {
            let e = rel_l2(
                fg.get(t.as_tensor()).unwrap(),
                wg.get(t.as_tensor()).unwrap(),
            );
            assert!(e <= 1e-6, "rel-L2 {e}");
        }
    }

    #[test]
    fn a_split_past_the_tokens_is_an_error() {
        let x = seeded_randn(1, 0.0, 1.0, &[1, 4, 2][..]);
        let r = seeded_randn(2, 0.0, 1.0, &[1, 2][..]);
        let m = GroupMod::split(&r, &r, 5).unwrap();
        let e = modulate(&x, &m, &m).unwrap_err().to_string();
        assert!(e.contains("split at token 5 of 4"), "{e}");
    }
}
