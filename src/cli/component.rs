//! `videovla component <name>`: run one network on tensors read from a safetensors file and
//! write its outputs to another. Tensor names are a contract with external tools and tests.

use super::GlobalOpts;
use anyhow::Result;
use clap::{Args, Subcommand};

#[derive(Args, Debug)]
pub struct ComponentArgs {
    #[command(subcommand)]
    pub cmd: ComponentCmd,
}

#[derive(Subcommand, Debug)]
pub enum ComponentCmd {
    /// diffusers CogVideoXTransformer3DModel: hidden_states, encoder_hidden_states, timestep
    /// [, rope_cos, rope_sin] -> sample.
    Transformer(super::component_transformer::TransformerArgs),
    /// VideoVLA DiT: noisy_latents [, image_latents], encoder_hidden_states, timestep,
    /// noisy_actions [, robot_ids] -> video_pred, action_pred.
    Dit(super::component_transformer::DitArgs),
    /// CogVideoX VAE encoder: sample [B,3,T,H,W] in [-1,1] -> latent_mean, latent_logvar.
    VaeEncode(super::component_vae::VaeEncodeArgs),
    /// CogVideoX VAE decoder: z [B,16,T,h,w] (unscaled) -> sample [B,3,T_out,8h,8w].
    VaeDecode(super::component_vae::VaeDecodeArgs),
    /// T5 v1.1 encoder: input_ids int64 [B,L] -> last_hidden_state [B,L,d_model] (no mask).
    T5(super::component_t5::T5Args),
}

pub fn run(g: &GlobalOpts, a: ComponentArgs) -> Result<()> {
    match a.cmd {
        ComponentCmd::Transformer(x) => super::component_transformer::run_transformer(g, x),
        ComponentCmd::Dit(x) => super::component_transformer::run_dit(g, x),
        ComponentCmd::VaeEncode(x) => super::component_vae::run_encode(g, x),
        ComponentCmd::VaeDecode(x) => super::component_vae::run_decode(g, x),
        ComponentCmd::T5(x) => super::component_t5::run(g, x),
    }
}
