//! The network: diffusers `CogVideoXTransformer3DModel.forward` plus the VideoVLA action tokens of
//! the released `DiffusionTransformer_withact` (token layout `[text | video | action]`).

use super::action::ActionEmbed;
use super::block::{Block, BlockContext, CausalMask, Layout};
use super::checkpoint::{checkpointed_block, GradSink};
use super::config::{AttentionMode, Objective, TransformerConfig};
use super::embeddings::{PatchEmbed, TimeEmbedding};
use super::grid_cache::{Grid, PerGrid};
use super::head::{unpatchify, OutputHead};
use super::inputs::{check_shape, DitInputs, DitOutput};
use super::norm::LayerNorm32;
use super::rope::RopeTables;
use crate::{Error, Result};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use std::sync::Arc;

const NO_ACTION_TOKENS_FOR_TIMESTEP: &str =
    "transformer input `action_timestep` given but the model has no action tokens";

/// The action modality of `DiffusionTransformer_withact`: token embedding and output head.
#[derive(Debug, Clone)]
struct ActionModules {
    embed: ActionEmbed,
    head: OutputHead,
}

/// `CogVideoXTransformer3DModel` (+ VideoVLA action tokens).
#[derive(Debug, Clone)]
pub struct Transformer {
    cfg: TransformerConfig,
    patch_embed: PatchEmbed,
    time_embedding: TimeEmbedding,
    blocks: Vec<Block>,
    norm_final: LayerNorm32,
    head: OutputHead,
    action: Option<ActionModules>,
    /// RoPE tables per latent grid (the configured one built at load).
    rope: Option<PerGrid<RopeTables>>,
    /// Causal-ablation masks per (text, video, action) token counts.
    masks: PerGrid<CausalMask>,
    device: Device,
    dtype: DType,
}

impl Transformer {
    /// Builds the network; `vb` paths reproduce diffusers key names (plus `action_*`).
    pub fn new(cfg: &TransformerConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate("")?;
        let p = cfg.patch_size;
        let action = if cfg.has_actions() {
            Some(ActionModules {
                embed: ActionEmbed::new(cfg, vb.clone())?,
                head: OutputHead::new(
                    cfg,
                    cfg.action_dim,
                    vb.pp("action_norm_out"),
                    vb.pp("action_proj_out"),
                )?,
            })
        } else {
            None
        };
        let rope = if cfg.use_rotary_positional_embeddings {
            let tables = PerGrid::default();
            let grid = Self::default_grid(cfg);
            tables.get_or_build(grid, || Self::build_rope(cfg, grid, vb.device()))?;
            Some(tables)
        } else {
            None
        };
        Ok(Self {
            cfg: cfg.clone(),
            patch_embed: PatchEmbed::new(cfg, vb.pp("patch_embed"))?,
            time_embedding: TimeEmbedding::new(cfg, vb.pp("time_embedding"))?,
            blocks: (0..cfg.num_layers)
                .map(|i| Block::new(cfg, vb.pp("transformer_blocks").pp(i)))
                .collect::<Result<Vec<_>>>()?,
            norm_final: LayerNorm32::new(
                cfg.inner_dim(),
                cfg.norm_eps,
                cfg.norm_elementwise_affine,
                vb.pp("norm_final"),
            )?,
            head: OutputHead::new(
                cfg,
                p * p * cfg.out_channels,
                vb.pp("norm_out"),
                vb.pp("proj_out"),
            )?,
            action,
            rope,
            masks: PerGrid::default(),
            device: vb.device().clone(),
            dtype: vb.dtype(),
        })
    }

    fn default_grid(cfg: &TransformerConfig) -> Grid {
        let f = match cfg.objective {
            Objective::ActionOnly => 1,
            _ => cfg.latent_frames(),
        };
        (
            f,
            cfg.sample_height / cfg.patch_size,
            cfg.sample_width / cfg.patch_size,
        )
    }

    fn build_rope(cfg: &TransformerConfig, grid: Grid, device: &Device) -> Result<RopeTables> {
        let base = (
            cfg.sample_height / cfg.patch_size,
            cfg.sample_width / cfg.patch_size,
        );
        RopeTables::new(cfg.attention_head_dim, grid, cfg.rope_grid, base, device)
    }

    /// RoPE tables for latent `frames x height x width` (in latent pixels) in the configured grid
    /// mode; build once per resolution and pass via [`DitInputs::rope`].
    pub fn rope_tables(&self, frames: usize, height: usize, width: usize) -> Result<RopeTables> {
        let p = self.cfg.patch_size;
        Self::build_rope(&self.cfg, (frames, height / p, width / p), &self.device)
    }

    pub fn config(&self) -> &TransformerConfig {
        &self.cfg
    }

    pub fn dtype(&self) -> DType {
        self.dtype
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// One denoiser call: returns the video and action v-predictions.
    pub fn forward(&self, inp: &DitInputs) -> Result<DitOutput> {
        self.forward_with(inp, None)
    }

    /// [`Self::forward`] with every block under activation checkpointing (training): the
    /// blocks' parameter gradients of the backward land in `sink`, to be added to the
    /// backward's own (`GradSink::drain_into`).
    pub fn forward_checkpointed(&self, inp: &DitInputs, sink: &GradSink) -> Result<DitOutput> {
        self.forward_with(inp, Some(sink))
    }

    fn forward_with(&self, inp: &DitInputs, sink: Option<&GradSink>) -> Result<DitOutput> {
        let dt = self.dtype;
        let (x, lat) = inp.video(&self.cfg, dt)?;
        // 1. time embedding(s).
        let temb = self.time_embedding.forward(inp.timestep, dt)?;
        // 2. patch embedding: text first, then video (t, h, w) row-major, then the actions
        // (released `ImagePatchEmbeddingMixin_withact`).
        let (mut e, mut h) = self.patch_embed.forward(inp.encoder_hidden_states, &x)?;
        let layout = Layout {
            text: e.dim(1)?,
            video: lat.tokens(),
            action: self
                .action
                .as_ref()
                .map_or(0, |_| self.cfg.num_action_tokens),
        };
        if let Some(a) = self.action_tokens(inp, lat.batch)? {
            h = Tensor::cat(&[&h, &a], 1)?;
        }
        let action_temb = self.action_time_embedding(inp, lat.batch)?;
        // 3. transformer blocks.
        let rope = self.rope_for(inp.rope, lat.grid())?;
        let mask = self.attention_mask(layout)?;
        let ctx = BlockContext {
            temb: &temb,
            action_temb: action_temb.as_ref(),
            layout,
            rope: rope.as_deref(),
            mask: mask.as_deref(),
        };
        for blk in &self.blocks {
            (h, e) = match sink {
                Some(sink) => checkpointed_block(blk, &h, &e, &ctx, sink)?,
                None => blk.forward(&h, &e, &ctx)?,
            };
        }
        let h = self.norm_final.forward(&h)?;
        // 4. output heads and unpatchify.
        let n = layout.video;
        let v = self.head.forward(&h.narrow(1, 0, n)?, &temb)?;
        let video = unpatchify(&v, lat.grid(), self.cfg.patch_size)?;
        let action = match &self.action {
            Some(am) => Some(am.head.forward(
                &h.narrow(1, n, layout.action)?,
                action_temb.as_ref().unwrap_or(&temb),
            )?),
            None => None,
        };
        Ok(DitOutput { video, action })
    }

    /// The action tokens `[B, K, D]`, or None for a model without them.
    fn action_tokens(&self, inp: &DitInputs, b: usize) -> Result<Option<Tensor>> {
        match (&self.action, inp.actions) {
            (Some(am), Some(a)) => Ok(Some(am.embed.forward(a, inp.robot_ids, b, self.dtype)?)),
            (Some(_), None) => Err(Error::msg(
                "transformer input `actions` is required: the model has action tokens",
            )),
            (None, Some(_)) => Err(Error::msg(
                "transformer input `actions` given but the model has no action tokens (num_action_tokens = 0)",
            )),
            (None, None) => Ok(None),
        }
    }

    /// Asynchronous noising: the action tokens' own time embedding (same MLP).
    fn action_time_embedding(&self, inp: &DitInputs, b: usize) -> Result<Option<Tensor>> {
        let Some(at) = inp.action_timestep else {
            return Ok(None);
        };
        if self.action.is_none() {
            return Err(Error::msg(NO_ACTION_TOKENS_FOR_TIMESTEP));
        }
        check_shape("action_timestep", at, &[Some(b)])?;
        Ok(Some(self.time_embedding.forward(at, self.dtype)?))
    }

    /// The causal ablation's mask (built once per token layout); None for full attention.
    fn attention_mask(&self, layout: Layout) -> Result<Option<Arc<CausalMask>>> {
        if self.cfg.attention != AttentionMode::Causal || layout.action == 0 {
            return Ok(None);
        }
        let counts = (layout.text, layout.video, layout.action);
        let mask = self
            .masks
            .get_or_build(counts, || CausalMask::new(layout, &self.device))?;
        Ok(Some(mask))
    }

    /// RoPE tables for `grid`: the caller's, or this model's (built once per grid).
    fn rope_for(&self, given: Option<&RopeTables>, grid: Grid) -> Result<Option<Arc<RopeTables>>> {
        let Some(tables) = &self.rope else {
            return Ok(None);
        };
        if let Some(r) = given {
            let n = grid.0 * grid.1 * grid.2;
            if r.len() < n {
                return Err(Error::msg(format!(
                    "rope tables cover {} video tokens, the input has {n}",
                    r.len()
                )));
            }
            return Ok(Some(Arc::new(r.clone())));
        }
        let built = tables.get_or_build(grid, || {
            tracing::debug!("RoPE tables built for grid {grid:?}");
            Self::build_rope(&self.cfg, grid, &self.device)
        })?;
        Ok(Some(built))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::transformer::load::expected_shapes;
    use candle_nn::VarMap;

    use crate::test_util::random_transformer as build;
    use crate::test_util::tiny_transformer as tiny;

    struct Io {
        x: Tensor,
        img: Tensor,
        txt: Tensor,
        t: Tensor,
        a: Tensor,
        ids: Tensor,
    }

    fn io(cfg: &TransformerConfig) -> Io {
        let d = Device::Cpu;
        let r = |s: &[usize]| Tensor::randn(0f32, 1.0, s, &d).unwrap();
        Io {
            x: r(&[2, 3, 4, 8, 8]),
            img: r(&[2, 3, 4, 8, 8]),
            txt: r(&[2, cfg.max_text_seq_length, cfg.text_embed_dim]),
            t: Tensor::new(&[999f32, 10.0], &d).unwrap(),
            a: r(&[2, cfg.num_action_tokens, cfg.action_dim]),
            ids: Tensor::new(&[7u32, 1], &d).unwrap(),
        }
    }

    fn run(m: &Transformer, io: &Io, x: &Tensor, img: &Tensor, a: &Tensor) -> DitOutput {
        let mut inp = DitInputs::new(x, &io.txt, &io.t);
        inp.image_latents = Some(img);
        inp.actions = Some(a);
        inp.robot_ids = Some(&io.ids);
        m.forward(&inp).unwrap()
    }

    use crate::test_util::max_abs_diff as diff;

    #[test]
    fn expected_shapes_match_what_new_reads() {
        for k in [0, 6] {
            let cfg = tiny(k);
            let vm = VarMap::new();
            let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
            Transformer::new(&cfg, vb).unwrap();
            let got: std::collections::BTreeMap<String, Vec<usize>> = vm
                .data()
                .lock()
                .unwrap()
                .iter()
                .map(|(k, v)| (k.clone(), v.dims().to_vec()))
                .collect();
            assert_eq!(got, expected_shapes(&cfg));
        }
    }

    #[test]
    fn outputs_have_documented_shapes_and_bidirectional_sees_actions() {
        let cfg = tiny(6);
        let (m, _vm) = build(&cfg);
        let io = io(&cfg);
        let o = run(&m, &io, &io.x, &io.img, &io.a);
        assert_eq!(o.video.dims(), &[2, 3, 4, 8, 8]);
        assert_eq!(o.action.as_ref().unwrap().dims(), &[2, 6, 7]);
        let a2 = (&io.a * 2.0).unwrap();
        let o2 = run(&m, &io, &io.x, &io.img, &a2);
        assert!(
            diff(&o.video, &o2.video) > 1e-4,
            "video must depend on actions"
        );
    }

    #[test]
    fn causal_attention_hides_actions_from_text_and_video() {
        let mut cfg = tiny(6);
        cfg.attention = AttentionMode::Causal;
        let (m, _vm) = build(&cfg);
        let io = io(&cfg);
        let o = run(&m, &io, &io.x, &io.img, &io.a);
        let a2 = (&io.a * 2.0).unwrap();
        let o2 = run(&m, &io, &io.x, &io.img, &a2);
        assert!(diff(&o.video, &o2.video) < 1e-6, "video saw the actions");
        assert!(diff(o.action.as_ref().unwrap(), o2.action.as_ref().unwrap()) > 1e-4);
        // Actions still see video.
        let x2 = (&io.x * 2.0).unwrap();
        let o3 = run(&m, &io, &x2, &io.img, &io.a);
        assert!(diff(o.action.as_ref().unwrap(), o3.action.as_ref().unwrap()) > 1e-4);
    }

    #[test]
    fn action_only_drops_future_frames() {
        let mut cfg = tiny(6);
        cfg.objective = Objective::ActionOnly;
        let (m, vm) = build(&cfg);
        let io = io(&cfg);
        let o = run(&m, &io, &io.x, &io.img, &io.a);
        assert_eq!(o.video.dims(), &[2, 1, 4, 8, 8]);
        // Same as the joint model on the observation frame alone.
        let mut joint = cfg.clone();
        joint.objective = Objective::Joint;
        let j = Transformer::new(
            &joint,
            VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu),
        )
        .unwrap();
        let x0 = io.x.narrow(1, 0, 1).unwrap();
        let i0 = io.img.narrow(1, 0, 1).unwrap();
        let oj = run(&j, &io, &x0, &i0, &io.a);
        assert!(diff(&o.video, &oj.video) < 1e-6);
        assert!(diff(o.action.as_ref().unwrap(), oj.action.as_ref().unwrap()) < 1e-6);
        // Future frames have no influence.
        let x2 = Tensor::cat(&[&x0, &(io.x.narrow(1, 1, 2).unwrap() * 5.0).unwrap()], 1).unwrap();
        let o2 = run(&m, &io, &x2, &io.img, &io.a);
        assert!(diff(o.action.as_ref().unwrap(), o2.action.as_ref().unwrap()) < 1e-6);
    }

    #[test]
    fn bad_inputs_are_errors_not_panics() {
        let cfg = tiny(6);
        let (m, _vm) = build(&cfg);
        let io = io(&cfg);
        let mut inp = DitInputs::new(&io.x, &io.txt, &io.t);
        inp.image_latents = Some(&io.img);
        let e = m.forward(&inp).unwrap_err().to_string();
        assert!(e.contains("actions"), "{e}");
        inp.actions = Some(&io.txt);
        let e = m.forward(&inp).unwrap_err().to_string();
        assert!(e.contains("actions") && e.contains("[2, 6, 7]"), "{e}");
        inp.actions = Some(&io.a);
        let bad = Tensor::new(&[100u32, 0], &Device::Cpu).unwrap();
        inp.robot_ids = Some(&bad);
        let e = m.forward(&inp).unwrap_err().to_string();
        assert!(e.contains("robot_ids") && e.contains("100"), "{e}");
    }

    /// `run` with the action tokens on their own timestep (async noising).
    fn run_async(m: &Transformer, io: &Io, ta: &Tensor) -> DitOutput {
        let mut inp = DitInputs::new(&io.x, &io.txt, &io.t);
        inp.image_latents = Some(&io.img);
        inp.actions = Some(&io.a);
        inp.robot_ids = Some(&io.ids);
        inp.action_timestep = Some(ta);
        m.forward(&inp).unwrap()
    }

    #[test]
    fn action_timestep_equal_to_timestep_is_the_shared_path() {
        let cfg = tiny(6);
        let (m, _vm) = build(&cfg);
        let io = io(&cfg);
        let o = run(&m, &io, &io.x, &io.img, &io.a);
        let oa = run_async(&m, &io, &io.t);
        assert_eq!(diff(&o.video, &oa.video), 0.0);
        assert_eq!(
            diff(o.action.as_ref().unwrap(), oa.action.as_ref().unwrap()),
            0.0
        );
    }

    #[test]
    fn action_timestep_drives_only_the_action_tokens() {
        let ta = Tensor::new(&[3f32, 700.0], &Device::Cpu).unwrap();
        // Bidirectional: the action modulation and head change the actions directly and the
        // video only through attention to the action tokens.
        let cfg = tiny(6);
        let (m, _vm) = build(&cfg);
        let io = io(&cfg);
        let o = run(&m, &io, &io.x, &io.img, &io.a);
        let oa = run_async(&m, &io, &ta);
        assert!(diff(o.action.as_ref().unwrap(), oa.action.as_ref().unwrap()) > 1e-4);
        assert!(diff(&o.video, &oa.video) > 1e-4);
        // Causal: text/video never attend to action keys, so the video is exactly unchanged.
        let mut cfg = tiny(6);
        cfg.attention = AttentionMode::Causal;
        let (m, _vm) = build(&cfg);
        let o = run(&m, &io, &io.x, &io.img, &io.a);
        let oa = run_async(&m, &io, &ta);
        assert_eq!(
            diff(&o.video, &oa.video),
            0.0,
            "video saw the action timestep"
        );
        assert!(diff(o.action.as_ref().unwrap(), oa.action.as_ref().unwrap()) > 1e-4);
        // Bad shape / no action tokens are errors.
        let mut inp = DitInputs::new(&io.x, &io.txt, &io.t);
        inp.image_latents = Some(&io.img);
        inp.actions = Some(&io.a);
        let one = Tensor::new(&[3f32], &Device::Cpu).unwrap();
        inp.action_timestep = Some(&one);
        let e = m.forward(&inp).unwrap_err().to_string();
        assert!(e.contains("action_timestep"), "{e}");
        let (m0, _vm0) = build(&tiny(0));
        let mut inp = DitInputs::new(&io.x, &io.txt, &io.t);
        inp.image_latents = Some(&io.img);
        inp.action_timestep = Some(&ta);
        let e = m0.forward(&inp).unwrap_err().to_string();
        assert!(e.contains("action_timestep"), "{e}");
    }

    /// Asynchronous noising in training: with the action tokens on their own timestep, the loss
    /// reaches the shared adaLN linears, the action head and the time MLP.
    #[test]
    fn async_action_timestep_gradients_reach_shared_and_action_params() {
        let cfg = tiny(6);
        let (m, vm) = build(&cfg);
        let io = io(&cfg);
        let ta = Tensor::new(&[3f32, 700.0], &Device::Cpu).unwrap();
        let o = run_async(&m, &io, &ta);
        let loss = (o.video.sqr().unwrap().mean_all().unwrap()
            + o.action.unwrap().sqr().unwrap().mean_all().unwrap())
        .unwrap();
        let g = loss.backward().unwrap();
        let data = vm.data().lock().unwrap();
        for name in [
            "transformer_blocks.0.norm1.linear.weight",
            "transformer_blocks.1.norm2.linear.weight",
            "action_norm_out.linear.weight",
            "time_embedding.linear_1.weight",
        ] {
            let gr = g
                .get(data[name].as_tensor())
                .unwrap_or_else(|| panic!("no grad for {name}"));
            let s = gr
                .abs()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(s.is_finite() && s > 0.0, "{name}: grad |sum| {s}");
        }
    }

    #[test]
    fn gradients_flow_through_every_op() {
        let cfg = tiny(6);
        let (m, vm) = build(&cfg);
        let io = io(&cfg);
        let o = run(&m, &io, &io.x, &io.img, &io.a);
        let loss = (o.video.sqr().unwrap().mean_all().unwrap()
            + o.action.unwrap().sqr().unwrap().mean_all().unwrap())
        .unwrap();
        let g = loss.backward().unwrap();
        let data = vm.data().lock().unwrap();
        for name in [
            "transformer_blocks.0.attn1.norm_q.weight",
            "action_robotid_embedding.weight",
            "patch_embed.pos_embedding",
            "transformer_blocks.1.norm1.linear.weight",
        ] {
            assert!(
                g.get(data[name].as_tensor()).is_some(),
                "no grad for {name}"
            );
        }
    }
}
