//! f32 access to CPU storage for the crate's custom CPU kernels (candle `CustomOp*` and
//! `InplaceOp*` implementations), with errors that name the op and the operand.

use candle_core::{backend::BackendStorage, CpuStorage, DType, Layout, Tensor};

/// The f32 elements of a contiguous CPU storage under `l`.
pub fn f32_slice<'a>(
    s: &'a CpuStorage,
    l: &Layout,
    op: &str,
    what: &str,
) -> candle_core::Result<&'a [f32]> {
    let (a, b) = l
        .contiguous_offsets()
        .ok_or_else(|| candle_core::Error::Msg(format!("{op}: contiguous {what} expected")))?;
    match s {
        CpuStorage::F32(v) => Ok(&v[a..b]),
        _ => candle_core::bail!("{op}: f32 {what} expected, got {:?}", s.dtype()),
    }
}

/// The f32 elements of a contiguous CPU storage under `l`, writable (in-place ops).
pub fn f32_slice_mut<'a>(
    s: &'a mut CpuStorage,
    l: &Layout,
    op: &str,
    what: &str,
) -> candle_core::Result<&'a mut [f32]> {
    let (a, b) = l
        .contiguous_offsets()
        .ok_or_else(|| candle_core::Error::Msg(format!("{op}: contiguous {what} expected")))?;
    let dtype = s.dtype();
    match s {
        CpuStorage::F32(v) => Ok(&mut v[a..b]),
        _ => candle_core::bail!("{op}: f32 {what} expected, got {dtype:?}"),
    }
}

/// `t` as a flat f32 vector (a copy; any dtype, layout and device).
pub fn f32_vec(t: &Tensor) -> candle_core::Result<Vec<f32>> {
    t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()
}
