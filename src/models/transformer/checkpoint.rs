//! Activation checkpointing per transformer block (`torch.utils.checkpoint`, as diffusers'
//! `CogVideoXTransformer3DModel` wraps each block in `_gradient_checkpointing_func`): the forward
//! keeps only a block's inputs and output, and the backward recomputes the block with its graph
//! and backpropagates through it. Less activation memory for one more block forward per step.
//!
//! The block runs as one custom op over `([text | hidden], temb, action temb)`. Its parameters
//! are not op arguments, so their gradients from the recomputation go to a [`GradSink`] that the
//! training step adds to the gradients of the outer backward.

use super::block::{Block, BlockContext, CausalMask, Layout};
use super::rope::RopeTables;
use crate::Result;
use candle_core::backprop::GradStore;
use candle_core::{CpuStorage, CustomOp3, Layout as StorageLayout, Shape, Storage, Tensor, Var};
use std::collections::HashMap;
use std::sync::{Arc, Mutex};

/// Parameter gradients of the recomputed blocks of one backward, keyed by the parameter.
#[derive(Debug, Clone, Default)]
pub struct GradSink(Arc<Mutex<HashMap<candle_core::TensorId, Tensor>>>);

impl GradSink {
    pub fn new() -> Self {
        Self::default()
    }

    fn add(&self, id: candle_core::TensorId, grad: Tensor) -> candle_core::Result<()> {
        let mut m = self.0.lock().map_err(|_| poisoned())?;
        let g = match m.remove(&id) {
            Some(prev) => (prev + grad)?,
            None => grad,
        };
        m.insert(id, g);
        Ok(())
    }

    /// Adds the collected gradients into `grads` (a parameter reached outside the checkpointed
    /// blocks as well gets the sum) and empties the sink.
    pub fn drain_into(&self, grads: &mut GradStore) -> Result<()> {
        let taken = std::mem::take(&mut *self.0.lock().map_err(|_| poisoned())?);
        for (id, g) in taken {
            let sum = match grads.get_id(id) {
                Some(prev) => (prev + &g)?,
                None => g,
            };
            grads.insert_id(id, sum);
        }
        Ok(())
    }

    /// Number of parameters holding a gradient.
    pub fn len(&self) -> usize {
        self.0.lock().map(|m| m.len()).unwrap_or(0)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

fn poisoned() -> candle_core::Error {
    candle_core::Error::Msg("gradient sink lock poisoned by a panicking backward".into())
}

/// One block with what every call of it shares.
struct BlockCall {
    block: Block,
    layout: Layout,
    rope: Option<RopeTables>,
    mask: Option<CausalMask>,
}

impl BlockCall {
    /// `[text | hidden]` -> the same after the block, with a graph when the inputs are variables.
    fn run(&self, x: &Tensor, temb: &Tensor, action_temb: Option<&Tensor>) -> Result<Tensor> {
        let l = self.layout.text;
        let n = x.dim(1)? - l;
        let ctx = BlockContext {
            temb,
            action_temb,
            layout: self.layout,
            rope: self.rope.as_ref(),
            mask: self.mask.as_ref(),
        };
        let (h, e) = self
            .block
            .forward(&x.narrow(1, l, n)?, &x.narrow(1, 0, l)?, &ctx)?;
        Ok(Tensor::cat(&[&e, &h], 1)?)
    }
}

/// The block as a custom op; `out` is its forward result, computed without keeping a graph.
struct BlockCheckpoint {
    call: BlockCall,
    has_action_temb: bool,
    out: Tensor,
    sink: GradSink,
}

impl CustomOp3 for BlockCheckpoint {
    fn name(&self) -> &'static str {
        "transformer-block-checkpoint"
    }

    fn cpu_fwd(
        &self,
        _: &CpuStorage,
        _: &StorageLayout,
        _: &CpuStorage,
        _: &StorageLayout,
        _: &CpuStorage,
        _: &StorageLayout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (s, lay) = self.out.storage_and_layout();
        match &*s {
            Storage::Cpu(c) => Ok((c.clone(), lay.shape().clone())),
            _ => Err(candle_core::Error::Msg(
                "block checkpoint: output not on the CPU".into(),
            )),
        }
    }

    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        _: &candle_core::CudaStorage,
        _: &StorageLayout,
        _: &candle_core::CudaStorage,
        _: &StorageLayout,
        _: &candle_core::CudaStorage,
        _: &StorageLayout,
    ) -> candle_core::Result<(candle_core::CudaStorage, Shape)> {
        use candle_core::backend::BackendStorage;
        let (s, lay) = self.out.storage_and_layout();
        match &*s {
            Storage::Cuda(c) => Ok((c.try_clone(lay)?, lay.shape().clone())),
            _ => Err(candle_core::Error::Msg(
                "block checkpoint: output not on the CUDA device".into(),
            )),
        }
    }

    fn bwd(
        &self,
        x: &Tensor,
        temb: &Tensor,
        action_temb: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let xv = Var::from_tensor(&x.detach())?;
        let tv = Var::from_tensor(&temb.detach())?;
        let av = match self.has_action_temb {
            true => Some(Var::from_tensor(&action_temb.detach())?),
            false => None,
        };
        let out = self
            .call
            .run(
                xv.as_tensor(),
                tv.as_tensor(),
                av.as_ref().map(Var::as_tensor),
            )
            .map_err(|e| candle_core::Error::Msg(format!("block checkpoint recompute: {e}")))?;
        let mut grads = (out * grad.detach())?.sum_all()?.backward()?;
        // A leaf's gradient keeps the graph that computed it (candle detaches only inner nodes'):
        // detached, the recomputed block is freed when this backward returns.
        let mut take = |t: &Tensor| grads.remove(t).map(|g| g.detach());
        let gx = take(xv.as_tensor());
        let gt = take(tv.as_tensor());
        let ga = av.as_ref().and_then(|v| take(v.as_tensor()));
        let ids: Vec<_> = grads.get_ids().copied().collect();
        for id in ids {
            if let Some(g) = grads.get_id(id) {
                self.sink.add(id, g.detach())?;
            }
        }
        Ok((gx, gt, ga))
    }
}

/// One block under checkpointing: `(h, e)` as [`Block::forward`], keeping none of the block's
/// intermediates; the parameters' gradients reach `sink` during the backward.
pub fn checkpointed_block(
    block: &Block,
    h: &Tensor,
    e: &Tensor,
    ctx: &BlockContext,
    sink: &GradSink,
) -> Result<(Tensor, Tensor)> {
    let l = ctx.layout.text;
    let x = Tensor::cat(&[e, h], 1)?.contiguous()?;
    let call = BlockCall {
        block: block.clone(),
        layout: ctx.layout,
        rope: ctx.rope.cloned(),
        mask: ctx.mask.cloned(),
    };
    let at = ctx.action_temb.map(Tensor::detach);
    let out = call
        .run(&x.detach(), &ctx.temb.detach(), at.as_ref())?
        .detach();
    let op = BlockCheckpoint {
        call,
        has_action_temb: ctx.action_temb.is_some(),
        out,
        sink: sink.clone(),
    };
    let third = ctx.action_temb.unwrap_or(ctx.temb);
    let y = x.apply_op3(ctx.temb, third, op)?;
    let n = y.dim(1)? - l;
    Ok((y.narrow(1, l, n)?, y.narrow(1, 0, l)?))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::transformer::{AttentionMode, DitInputs, TransformerConfig};
    use crate::test_util::{random_transformer, rel_l2, tiny_transformer};
    use candle_core::Device;

    /// Every parameter's and the input's gradient through checkpointed blocks equals the plain
    /// backward's, for both attention modes and with the action tokens' own timestep.
    #[test]
    fn checkpointed_blocks_give_the_plain_gradients() {
        let dev = Device::Cpu;
        for attention in [AttentionMode::Bidirectional, AttentionMode::Causal] {
            let cfg = TransformerConfig {
                num_layers: 3,
                sample_width: 6,
                sample_height: 6,
                sample_frames: 5,
                attention,
                ..tiny_transformer(3)
            };
            let (m, vm) = random_transformer(&cfg);
            let r = |s: &[usize]| Tensor::randn(0f32, 1.0, s, &dev).unwrap();
            let x = Var::from_tensor(&r(&[2, 2, 4, 6, 6])).unwrap();
            let (img, txt, a) = (r(&[2, 2, 4, 6, 6]), r(&[2, 5, 12]), r(&[2, 3, 7]));
            let (wv, wa) = (r(&[2, 2, 4, 6, 6]), r(&[2, 3, 7]));
            let t = Tensor::new(&[300f32, 750.0], &dev).unwrap();
            let ta = Tensor::new(&[20f32, 980.0], &dev).unwrap();
            let ids = Tensor::new(&[7u32, 3], &dev).unwrap();
            let mut inp = DitInputs::new(x.as_tensor(), &txt, &t);
            inp.image_latents = Some(&img);
            inp.actions = Some(&a);
            inp.robot_ids = Some(&ids);
            inp.action_timestep = Some(&ta);
            let loss = |sink: Option<&GradSink>| {
                let out = match sink {
                    Some(s) => m.forward_checkpointed(&inp, s),
                    None => m.forward(&inp),
                }
                .unwrap();
                let v = (out.video.clone() * &wv).unwrap().sum_all().unwrap();
                let act = (out.action.unwrap() * &wa).unwrap().sum_all().unwrap();
                ((v + act).unwrap(), out.video)
            };
            let (l0, v0) = loss(None);
            let g0 = l0.backward().unwrap();
            let sink = GradSink::new();
            let (l1, v1) = loss(Some(&sink));
            assert_eq!(
                v0.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                v1.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                "{attention:?}: the checkpointed forward differs"
            );
            let mut g1 = l1.backward().unwrap();
            assert!(
                sink.len() >= 3,
                "{attention:?}: no block gradients in the sink"
            );
            sink.drain_into(&mut g1).unwrap();
            assert!(sink.is_empty());
            let data = vm.data().lock().unwrap();
            let mut names: Vec<_> = data.keys().cloned().collect();
            names.sort();
            for name in &names {
                let p = data[name].as_tensor();
                let (a, b) = (g1.get(p), g0.get(p));
                let (a, b) = match (a, b) {
                    (Some(a), Some(b)) => (a, b),
                    (None, None) => continue,
                    _ => panic!("{attention:?} {name}: gradient present on one side only"),
                };
                let e = rel_l2(a, b);
                assert!(e <= 1e-6, "{attention:?} {name}: rel-L2 {e:e}");
            }
            let e = rel_l2(
                g1.get(x.as_tensor()).unwrap(),
                g0.get(x.as_tensor()).unwrap(),
            );
            assert!(e <= 1e-6, "{attention:?} input: rel-L2 {e:e}");
        }
    }
}
