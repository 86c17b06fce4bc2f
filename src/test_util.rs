//! Helpers shared by the unit tests (compiled only for `cargo test`).

use crate::models::transformer::{expected_shapes, RopeGrid, Transformer, TransformerConfig};
use candle_core::{DType, Device, Tensor};
use candle_nn::{Init, VarBuilder, VarMap};

/// max |a - b| over all elements, both taken to f32 first.
pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    let f = |t: &Tensor| t.to_dtype(DType::F32);
    (|| {
        (f(a)? - f(b)?)?
            .abs()?
            .flatten_all()?
            .max(0)?
            .to_scalar::<f32>()
    })()
    .unwrap()
}

/// ||a - b|| / ||b|| (L2 over all elements, sums in f32).
/// A seeded standard-normal tensor `mean + std·N(0, 1)` (f32, CPU), reproducible run to run.
pub fn seeded_randn(
    seed: u64,
    mean: f32,
    std: f32,
    shape: impl Into<candle_core::Shape>,
) -> Tensor {
    let shape = shape.into();
    let mut rng = crate::util::rng::Rng::new(seed);
    let v: Vec<f32> = (0..shape.elem_count())
        .map(|_| mean + std * rng.normal() as f32)
        .collect();
    Tensor::from_vec(v, shape, &candle_core::Device::Cpu).unwrap()
}

pub fn rel_l2(a: &Tensor, b: &Tensor) -> f32 {
    let sq = |t: &Tensor| t.sqr()?.sum_all()?.to_scalar::<f32>();
    (|| Ok::<_, candle_core::Error>((sq(&(a - b)?)? / sq(b)?).sqrt()))().unwrap()
}

/// The tiny DiT of the unit tests: 2 heads x 16, 2 layers, 8x8x9 latents, 5 text tokens and
/// `actions` action tokens, integer RoPE grid.
pub fn tiny_transformer(actions: usize) -> TransformerConfig {
    TransformerConfig {
        num_attention_heads: 2,
        attention_head_dim: 16,
        in_channels: 8,
        out_channels: 4,
        time_embed_dim: 16,
        text_embed_dim: 12,
        num_layers: 2,
        sample_width: 8,
        sample_height: 8,
        sample_frames: 9,
        max_text_seq_length: 5,
        use_rotary_positional_embeddings: true,
        use_learned_positional_embeddings: true,
        num_action_tokens: actions,
        rope_grid: RopeGrid::Integer,
        ..Default::default()
    }
}

/// A VarMap-backed DiT of `cfg` with every tensor drawn from N(0, 0.3²) (so nothing hides behind
/// zeros), and its VarMap for gradients.
pub fn random_transformer(cfg: &TransformerConfig) -> (Transformer, VarMap) {
    let vm = VarMap::new();
    for (name, shape) in expected_shapes(cfg) {
        let init = Init::Randn {
            mean: 0.0,
            stdev: 0.3,
        };
        vm.get(shape.as_slice(), &name, init, DType::F32, &Device::Cpu)
            .unwrap();
    }
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    (Transformer::new(cfg, vb).unwrap(), vm)
}
