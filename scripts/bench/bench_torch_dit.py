"""DiT forward timing of diffusers CogVideoXTransformer3DModel (mid-size I2V config), 2 threads.

  python scripts/bench/bench_torch_dit.py DIR make   # writes DIR/model (random weights) + DIR/in.safetensors
  python scripts/bench/bench_torch_dit.py DIR run    # median of 3 forwards (after 1 warm-up)
The Rust side: VIDEOVLA_BENCH_DIT=DIR cargo test --release --test transformer_parity -- --ignored bench_dit --nocapture
"""
import sys, time, torch, pathlib
from diffusers import CogVideoXTransformer3DModel
from safetensors.torch import save_file
torch.set_num_threads(2)
out = pathlib.Path(sys.argv[1]); mode = sys.argv[2]
cfg = dict(num_attention_heads=8, attention_head_dim=64, in_channels=32, out_channels=16, time_embed_dim=512,
           text_embed_dim=512, num_layers=8, sample_width=32, sample_height=32, sample_frames=13, patch_size=2,
           max_text_seq_length=226, use_rotary_positional_embeddings=True, use_learned_positional_embeddings=True)
if mode == "make":
    torch.manual_seed(0)
    m = CogVideoXTransformer3DModel(**cfg).eval()
    m.save_pretrained(out / "model")
    g = torch.Generator().manual_seed(1)
    save_file({"hidden_states": torch.randn(1, 4, 32, 32, 32, generator=g),
               "encoder_hidden_states": torch.randn(1, 226, 512, generator=g),
               "timestep": torch.tensor([500], dtype=torch.int64)}, str(out / "in.safetensors"))
else:
    from safetensors.torch import load_file
    m = CogVideoXTransformer3DModel.from_pretrained(out / "model").eval()
    io = load_file(str(out / "in.safetensors"))
    from diffusers.models.embeddings import get_3d_rotary_pos_embed
    rope = get_3d_rotary_pos_embed(64, ((0, 0), (16, 16)), (16, 16), 4)
    ts = []
    with torch.no_grad():
        m(io["hidden_states"], io["encoder_hidden_states"], io["timestep"], image_rotary_emb=rope)
        for _ in range(3):
            t0 = time.perf_counter(); m(io["hidden_states"], io["encoder_hidden_states"], io["timestep"], image_rotary_emb=rope); ts.append(time.perf_counter() - t0)
    print("torch", sorted(ts)[1])
