//! Parity of the candle CogVideoX VAE with diffusers `AutoencoderKLCogVideoX` (fixtures from
//! `scripts/fixtures/vae.py`, which runs the real diffusers class).

mod common;

use candle_core::{DType, Tensor};
use common::{fixture, load_tensors, manifest, max_abs, rel_l2};
use std::collections::HashMap;
use videovla::models::vae::{
    frame_chunks, to_frame_major, AutoencoderKLCogVideoX, Tiling, VaeParts,
};

const TOL: f64 = 1e-5;

fn case(
    name: &str,
) -> (
    AutoencoderKLCogVideoX,
    HashMap<String, Tensor>,
    serde_json::Value,
) {
    let m = manifest("vae");
    let entry = m["cases"][name].clone();
    assert!(entry.is_object(), "no fixture case {name}");
    let model = fixture(entry["model"].as_str().unwrap());
    let vae = AutoencoderKLCogVideoX::load(&model, common::dtype(), &common::device()).unwrap();
    let t = load_tensors(&fixture("vae").join(entry["file"].as_str().unwrap()));
    (vae, t, entry)
}

fn check(what: &str, got: &Tensor, want: &Tensor) {
    assert_eq!(got.dims(), want.dims(), "{what}: shape");
    let r = rel_l2(got, want);
    let tol = common::tol(TOL);
    eprintln!("{what}: rel-L2 {r:.2e}");
    assert!(
        r <= tol,
        "{what}: rel-L2 {r:.3e} > {tol:e} (max |d| {:.3e})",
        max_abs(got, want)
    );
}

fn encode_case(name: &str) {
    let (vae, t, _) = case(name);
    let x = t["inputs.sample"].to_dtype(common::dtype()).unwrap();
    let post = vae.encode(&x).unwrap();
    check(
        &format!("{name} mean"),
        &post.mean,
        &t["outputs.latent_mean"],
    );
    check(
        &format!("{name} logvar"),
        &post.logvar,
        &t["outputs.latent_logvar"],
    );
}

fn decode_case(name: &str) {
    let (vae, t, _) = case(name);
    let y = vae
        .decode(&t["inputs.z"].to_dtype(common::dtype()).unwrap())
        .unwrap();
    check(&format!("{name} sample"), &y, &t["outputs.sample"]);
}

#[test]
fn encode_9_frames_batch_2() {
    encode_case("encode_a_9");
}

#[test]
fn encode_single_frame_observation_path() {
    encode_case("encode_a_t1");
}

#[test]
fn encode_second_config() {
    encode_case("encode_b_17");
}

#[test]
fn decode_3_latents_single_chunk() {
    decode_case("decode_a_3");
}

#[test]
fn decode_even_latents_batch_2() {
    decode_case("decode_a_4");
}

#[test]
fn decode_second_config() {
    decode_case("decode_b_5");
}

/// Cache slot names are module paths under the encoder/decoder root.
fn cache_by_name(
    names: &[String],
    cache: &videovla::models::vae::ConvCache,
    root: &str,
) -> HashMap<String, Tensor> {
    names
        .iter()
        .enumerate()
        .filter_map(|(i, n)| {
            let n = n.strip_prefix(root).unwrap_or(n).to_string();
            cache.get(i).map(|t| (n, t.clone()))
        })
        .collect()
}

#[test]
fn encode_17_frames_two_chunks_with_cache() {
    let (vae, t, entry) = case("encode_a_17");
    let x = &t["inputs.sample"];
    let post = vae.encode(x).unwrap();
    check("mean", &post.mean, &t["outputs.latent_mean"]);
    check("logvar", &post.logvar, &t["outputs.latent_logvar"]);

    // Chunking is upstream's, and each chunk plus the cache it hands on match.
    let chunks = frame_chunks(17, videovla::models::vae::SAMPLE_FRAMES_BATCH);
    let want: Vec<(usize, usize)> = serde_json::from_value(entry["chunks"].clone()).unwrap();
    assert_eq!(chunks, want);
    let xf = to_frame_major(x).unwrap();
    let mut cache = vae.encoder().unwrap().new_cache();
    let h0 = vae
        .encoder()
        .unwrap()
        .forward(&xf.narrow(1, 0, 9).unwrap(), &mut cache)
        .unwrap();
    check(
        "chunk0",
        &h0.permute((0, 2, 1, 3, 4)).unwrap(),
        &t["intermediates.chunk0_moments"],
    );
    let named = cache_by_name(vae.encoder().unwrap().cache_names(), &cache, "encoder.");
    let mut n = 0;
    for (k, want) in t
        .iter()
        .filter_map(|(k, v)| k.strip_prefix("intermediates.cache.").map(|k| (k, v)))
    {
        let got = named.get(k).unwrap_or_else(|| panic!("no cache slot {k}"));
        check(
            &format!("cache {k}"),
            &got.permute((0, 2, 1, 3, 4)).unwrap(),
            want,
        );
        n += 1;
    }
    assert!(n >= 3);
    let h1 = vae
        .encoder()
        .unwrap()
        .forward(&xf.narrow(1, 9, 8).unwrap(), &mut cache)
        .unwrap();
    check(
        "chunk1",
        &h1.permute((0, 2, 1, 3, 4)).unwrap(),
        &t["intermediates.chunk1_moments"],
    );
}

#[test]
fn decode_13_latents_six_chunks_with_cache() {
    let (vae, t, entry) = case("decode_a_13");
    let z = &t["inputs.z"];
    let y = vae.decode(z).unwrap();
    check("sample", &y, &t["outputs.sample"]);
    assert_eq!(y.dim(2).unwrap(), 49);
    let want: Vec<(usize, usize)> = serde_json::from_value(entry["chunks"].clone()).unwrap();
    assert_eq!(
        frame_chunks(13, videovla::models::vae::LATENT_FRAMES_BATCH),
        want
    );
    let zf = to_frame_major(z).unwrap();
    let mut cache = vae.decoder().unwrap().new_cache();
    let y0 = vae
        .decoder()
        .unwrap()
        .forward(&zf.narrow(1, 0, 3).unwrap(), &mut cache)
        .unwrap();
    check(
        "chunk0",
        &y0.permute((0, 2, 1, 3, 4)).unwrap(),
        &t["intermediates.chunk0_sample"],
    );
    let named = cache_by_name(vae.decoder().unwrap().cache_names(), &cache, "decoder.");
    for (k, want) in t
        .iter()
        .filter_map(|(k, v)| k.strip_prefix("intermediates.cache.").map(|k| (k, v)))
    {
        let got = named.get(k).unwrap_or_else(|| panic!("no cache slot {k}"));
        check(
            &format!("cache {k}"),
            &got.permute((0, 2, 1, 3, 4)).unwrap(),
            want,
        );
    }
}

#[test]
fn posterior_sample_with_recorded_noise() {
    let (vae, t, _) = case("sample_a_5");
    let x = t["inputs.sample"].to_dtype(common::dtype()).unwrap();
    let post = vae.encode(&x).unwrap();
    check("mode", post.mode(), &t["outputs.latent_mean"]);
    let s = post.sample_with_noise(&t["inputs.noise"]).unwrap();
    check("sample", &s, &t["outputs.latent_sample"]);
    // Seeded sampling is reproducible and differs between seeds.
    let a = post.sample(3).unwrap();
    let b = post.sample(3).unwrap();
    assert_eq!(max_abs(&a, &b), 0.0);
    assert!(max_abs(&a, &post.sample(4).unwrap()) > 0.0);
}

#[test]
fn tiled_encode_decode_match_upstream() {
    let (mut vae, t, entry) = case("tiled_a");
    let tl = &entry["tiling"];
    let tiling = Tiling {
        tile_sample_min_height: tl["tile_sample_min_height"].as_u64().unwrap() as usize,
        tile_sample_min_width: tl["tile_sample_min_width"].as_u64().unwrap() as usize,
        tile_overlap_factor_height: tl["tile_overlap_factor_height"].as_f64().unwrap(),
        tile_overlap_factor_width: tl["tile_overlap_factor_width"].as_f64().unwrap(),
    };
    // Untiled first (also checks against upstream's untiled run of the same inputs).
    let mean_u = vae.encode(&t["inputs.sample"]).unwrap().mean;
    check(
        "untiled mean",
        &mean_u,
        &t["intermediates.untiled_latent_mean"],
    );
    let y_u = vae.decode(&t["inputs.z"]).unwrap();
    check("untiled sample", &y_u, &t["intermediates.untiled_sample"]);

    vae.set_tiling(Some(tiling)).unwrap();
    let x = t["inputs.sample"].to_dtype(common::dtype()).unwrap();
    let post = vae.encode(&x).unwrap();
    check("tiled mean", &post.mean, &t["outputs.latent_mean"]);
    check("tiled logvar", &post.logvar, &t["outputs.latent_logvar"]);
    let y = vae.decode(&t["inputs.z"]).unwrap();
    check("tiled sample", &y, &t["outputs.sample"]);
    // Tiled vs untiled: upstream's own difference on this randomised net is large (max |d| ~3.8,
    // so diffusers' "< 0.5" test tolerance does not apply here); ours must be the same difference.
    let d_ours = (&y - &y_u).unwrap();
    let d_up = (&t["outputs.sample"] - &t["intermediates.untiled_sample"]).unwrap();
    assert!(
        rel_l2(&d_ours, &d_up) < 1e-4,
        "tiled-untiled differs from upstream's"
    );
    assert!(max_abs(&y, &y_u) > 0.0, "the tiled path did not run");
    // An image that fits in one tile is not tiled (upstream's size test), so equals untiled.
    let small = t["inputs.z"]
        .narrow(3, 0, 4)
        .unwrap()
        .narrow(4, 0, 4)
        .unwrap();
    let y_small = vae.decode(&small).unwrap();
    vae.set_tiling(None).unwrap();
    assert_eq!(max_abs(&y_small, &vae.decode(&small).unwrap()), 0.0);
}

#[test]
fn tiling_that_cannot_run_is_an_error() {
    let (mut vae, _, _) = case("decode_a_3");
    let bad = Tiling {
        tile_sample_min_height: 8,
        tile_sample_min_width: 32,
        tile_overlap_factor_height: 0.25,
        tile_overlap_factor_width: 0.25,
    };
    let e = vae.set_tiling(Some(bad)).unwrap_err().to_string();
    assert!(e.contains("tile_sample_min_height"), "{e}");
    let bad = Tiling {
        tile_overlap_factor_height: 1.0,
        ..Tiling::from_config(&vae.cfg)
    };
    assert!(vae.set_tiling(Some(bad)).is_err());
}

#[test]
fn bad_shapes_are_rejected_with_nearest_sizes() {
    let (vae, _, _) = case("decode_a_3");
    let x = Tensor::zeros((1, 3, 8, 32, 32), DType::F32, &common::device()).unwrap();
    let e = vae.encode(&x).unwrap_err().to_string();
    assert!(
        e.contains("8 frames") && e.contains("nearest valid: 9"),
        "{e}"
    );
    let x = Tensor::zeros((1, 3, 9, 30, 32), DType::F32, &common::device()).unwrap();
    let e = vae.encode(&x).unwrap_err().to_string();
    assert!(e.contains("height 30") && e.contains("32"), "{e}");
    let z = Tensor::zeros((1, 5, 2, 4, 4), DType::F32, &common::device()).unwrap();
    assert!(vae.decode(&z).is_err());
}

#[test]
fn cli_vae_encode_and_decode() {
    let dir = tempfile::tempdir().unwrap();
    let (_, t, _) = case("encode_a_9");
    let model = fixture("models/vae-tiny");
    let enc_in = dir.path().join("video_in.safetensors");
    let input = HashMap::from([("sample".to_string(), t["inputs.sample"].clone())]);
    candle_core::safetensors::save(&input, &enc_in).unwrap();
    let enc_out = dir.path().join("latents.safetensors");
    let o = common::videovla(&[
        "-q",
        "component",
        "vae-encode",
        "--model",
        model.to_str().unwrap(),
        "--input",
        enc_in.to_str().unwrap(),
        "--output",
        enc_out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    let got = load_tensors(&enc_out);
    check("cli mean", &got["latent_mean"], &t["outputs.latent_mean"]);
    check(
        "cli logvar",
        &got["latent_logvar"],
        &t["outputs.latent_logvar"],
    );

    let (_, t, _) = case("decode_a_3");
    let dec_in = dir.path().join("z_in.safetensors");
    let input = HashMap::from([("z".to_string(), t["inputs.z"].clone())]);
    candle_core::safetensors::save(&input, &dec_in).unwrap();
    let dec_out = dir.path().join("video.safetensors");
    let o = common::videovla(&[
        "-q",
        "component",
        "vae-decode",
        "--model",
        model.to_str().unwrap(),
        "--input",
        dec_in.to_str().unwrap(),
        "--output",
        dec_out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    check(
        "cli sample",
        &load_tensors(&dec_out)["sample"],
        &t["outputs.sample"],
    );

    // A bad frame count fails with a message, not a panic.
    let bad = dir.path().join("bad.safetensors");
    let x = Tensor::zeros((1, 3, 6, 16, 16), DType::F32, &common::device()).unwrap();
    candle_core::safetensors::save(&HashMap::from([("sample".to_string(), x)]), &bad).unwrap();
    let o = common::videovla(&[
        "-q",
        "component",
        "vae-encode",
        "--model",
        model.to_str().unwrap(),
        "--input",
        bad.to_str().unwrap(),
        "--output",
        enc_out.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    let e = common::stderr(&o);
    assert!(e.contains("nearest valid: 5"), "{e}");
}

/// f16 on the CPU takes the candle-op path (no fast kernels): close to the f32 reference.
#[test]
fn f16_generic_path_is_close() {
    let (_, t, _) = case("encode_a_17");
    let model = fixture("models/vae-tiny");
    let vae = AutoencoderKLCogVideoX::load(&model, DType::F16, &common::device()).unwrap();
    let mean = vae.encode(&t["inputs.sample"]).unwrap().mean;
    assert_eq!(mean.dtype(), DType::F16);
    let r = rel_l2(
        &mean.to_dtype(DType::F32).unwrap(),
        &t["outputs.latent_mean"],
    );
    assert!(r < 2e-2, "f16 encode rel-L2 {r:.3e}");
    let (_, t, _) = case("decode_a_4");
    let y = vae.decode(&t["inputs.z"]).unwrap();
    let r = rel_l2(&y.to_dtype(DType::F32).unwrap(), &t["outputs.sample"]);
    assert!(r < 2e-2, "f16 decode rel-L2 {r:.3e}");
}

#[test]
fn encoder_only_and_decoder_only_loads_match_the_reference() {
    // predict/serve/train build only the encoder, imagine loads the decoder after the DiT.
    let m = manifest("vae");
    for (name, half) in [
        ("encode_a_9", VaeParts::Encoder),
        ("decode_a_3", VaeParts::Decoder),
    ] {
        let entry = &m["cases"][name];
        let model = fixture(entry["model"].as_str().unwrap());
        let t = load_tensors(&fixture("vae").join(entry["file"].as_str().unwrap()));
        let vae = AutoencoderKLCogVideoX::load_parts(&model, DType::F32, &common::device(), half)
            .unwrap();
        match half {
            VaeParts::Encoder => {
                let x = t["inputs.sample"].to_dtype(common::dtype()).unwrap();
                let post = vae.encode(&x).unwrap();
                check("encoder-only mean", post.mode(), &t["outputs.latent_mean"]);
                let z = Tensor::zeros(
                    (1, vae.cfg.latent_channels, 1, 2, 2),
                    DType::F32,
                    &common::device(),
                )
                .unwrap();
                let e = vae.decode(&z).unwrap_err().to_string();
                assert!(e.contains("without its decoder"), "{e}");
            }
            _ => {
                let got = vae.decode(&t["inputs.z"]).unwrap();
                check("decoder-only sample", &got, &t["outputs.sample"]);
                let x = Tensor::zeros((1, 3, 1, 8, 8), DType::F32, &common::device()).unwrap();
                let e = vae.encode(&x).unwrap_err().to_string();
                assert!(e.contains("without its encoder"), "{e}");
            }
        }
    }
}
