//! Synthetic checkpoints with real shapes and no real bytes: the tensor names and shapes a model
//! reads (recorded by building it on [`ShapeRecorder`]) written as an all-zero safetensors file
//! whose data region is a sparse hole. Used to load and time the 5B layout without its weights.

use crate::{Error, Result};
use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::VarBuilder;
use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;
use std::sync::Mutex;

/// A `VarBuilder` backend that hands out zero tensors of the requested shape (broadcast views:
/// nothing is allocated) and remembers every name and shape asked for.
#[derive(Default)]
pub struct ShapeRecorder {
    seen: Mutex<BTreeMap<String, Vec<usize>>>,
}

impl SimpleBackend for ShapeRecorder {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        self.seen
            .lock()
            .map_err(|_| candle_core::Error::Msg("shape recorder poisoned".into()))?
            .insert(name.to_string(), s.dims().to_vec());
        Tensor::zeros((), dtype, dev)?.broadcast_as(s)
    }

    fn get_unchecked(&self, name: &str, _: DType, _: &Device) -> candle_core::Result<Tensor> {
        candle_core::bail!("shape recorder: `{name}` was asked for without a shape")
    }

    fn contains_tensor(&self, _: &str) -> bool {
        true
    }
}

/// The names and shapes `build` reads from its `VarBuilder` (f32, CPU).
pub fn record_shapes<T>(
    build: impl FnOnce(VarBuilder) -> Result<T>,
) -> Result<BTreeMap<String, Vec<usize>>> {
    let rec = std::sync::Arc::new(ShapeRecorder::default());
    let backend: Box<dyn SimpleBackend> = Box::new(Shared(rec.clone()));
    drop(build(VarBuilder::from_backend(
        backend,
        DType::F32,
        Device::Cpu,
    ))?);
    let seen = rec
        .seen
        .lock()
        .map_err(|_| Error::msg("shape recorder poisoned"))?
        .clone();
    Ok(seen)
}

/// Lets [`record_shapes`] read the recorder back after the `VarBuilder` took its box.
struct Shared(std::sync::Arc<ShapeRecorder>);

impl SimpleBackend for Shared {
    fn get(
        &self,
        s: Shape,
        name: &str,
        h: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        self.0.get(s, name, h, dtype, dev)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.0.get_unchecked(name, dtype, dev)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.0.contains_tensor(name)
    }
}

/// Writes a safetensors file whose tensors (`dtype` "BF16", "F32", ...) are all zero, without
/// writing their bytes (the data region is a sparse hole). Returns the file size.
pub fn write_sparse_safetensors(
    path: &Path,
    tensors: &BTreeMap<String, Vec<usize>>,
    dtype: &str,
) -> Result<u64> {
    let size = match dtype {
        "BF16" | "F16" => 2,
        "F32" => 4,
        _ => {
            return Err(Error::msg(format!(
                "synthetic checkpoint: unsupported dtype {dtype}"
            )))
        }
    };
    let mut header = serde_json::Map::new();
    let mut off = 0usize;
    for (name, shape) in tensors {
        let n = shape.iter().product::<usize>() * size;
        header.insert(
            name.clone(),
            serde_json::json!({"dtype": dtype, "shape": shape, "data_offsets": [off, off + n]}),
        );
        off += n;
    }
    let mut h = serde_json::to_vec(&serde_json::Value::Object(header))
        .map_err(|e| Error::msg(e.to_string()))?;
    // Pad to 8 bytes as the reference writer does (alignment of the data region).
    while !h.len().is_multiple_of(8) {
        h.push(b' ');
    }
    let mut f = std::fs::File::create(path).map_err(|e| Error::io(path, e))?;
    f.write_all(&(h.len() as u64).to_le_bytes())
        .and_then(|_| f.write_all(&h))
        .map_err(|e| Error::io(path, e))?;
    let total = 8 + h.len() as u64 + off as u64;
    f.set_len(total).map_err(|e| Error::io(path, e))?;
    Ok(total)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::vae::{AutoencoderKLCogVideoX, VaeConfig};

    /// The recorded VAE layout is exactly what the tiny bundle's real file holds, so a sparse
    /// file written from it loads.
    #[test]
    fn recorded_vae_shapes_match_a_real_checkpoint_and_load() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/tiny-videovla/vae");
        let cfg = VaeConfig::from_path(&dir.join("config.json")).unwrap();
        let got = record_shapes(|vb| AutoencoderKLCogVideoX::new(&cfg, vb)).unwrap();
        let real = candle_core::safetensors::load(
            dir.join("diffusion_pytorch_model.safetensors"),
            &Device::Cpu,
        )
        .unwrap();
        let want: BTreeMap<String, Vec<usize>> = real
            .iter()
            .map(|(k, v)| (k.clone(), v.dims().to_vec()))
            .collect();
        assert_eq!(got, want);
        let tmp = tempfile::tempdir().unwrap();
        std::fs::copy(dir.join("config.json"), tmp.path().join("config.json")).unwrap();
        let f = tmp.path().join("diffusion_pytorch_model.safetensors");
        write_sparse_safetensors(&f, &got, "BF16").unwrap();
        let vae = AutoencoderKLCogVideoX::load(tmp.path(), DType::F32, &Device::Cpu).unwrap();
        let z = Tensor::ones((1, 4, 1, 4, 4), DType::F32, &Device::Cpu).unwrap();
        let y = vae.decode(&z).unwrap();
        assert_eq!(y.dims(), &[1, 3, 1, 32, 32]);
    }
}
