//! Finiteness checks on model outputs: a stage that produced NaN or infinity is an error
//! naming the stage, never a result.

/// Errors when `t` holds a NaN or an infinity: `what` names the stage and tensor, the message
/// says how many values are bad. One reduction on the happy path (0 * x is NaN exactly where x is
/// not finite).
pub fn ensure_finite(t: &candle_core::Tensor, what: &str) -> crate::Result<()> {
    let x = t.to_dtype(candle_core::DType::F32)?.flatten_all()?;
    let probe = (&x * 0.0)?.sum_all()?.to_scalar::<f32>()?;
    if probe == 0.0 {
        return Ok(());
    }
    let v = x.to_vec1::<f32>()?;
    let nan = v.iter().filter(|x| x.is_nan()).count();
    let inf = v.iter().filter(|x| x.is_infinite()).count();
    Err(crate::Error::NonFinite {
        what: what.to_string(),
        found: format!(
            "{nan} NaN and {inf} infinite of {} values (shape {:?})",
            v.len(),
            t.dims()
        ),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn non_finite_values_are_counted_and_named() {
        let dev = candle_core::Device::Cpu;
        let ok = candle_core::Tensor::new(&[1f32, -2.0, 0.0], &dev).unwrap();
        ensure_finite(&ok, "x").unwrap();
        let bad = candle_core::Tensor::new(&[1f32, f32::NAN, f32::INFINITY, 2.0], &dev).unwrap();
        let e = ensure_finite(&bad, "denoise: actions")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("denoise: actions") && e.contains("1 NaN and 1 infinite of 4"),
            "{e}"
        );
        let big = candle_core::Tensor::new(&[f32::MAX, f32::MAX], &dev).unwrap();
        ensure_finite(&big, "x").unwrap();
    }
}
