//! Decoded tensors and dtypes, and the little-endian codec of §2.2.5 / §4.2.

use std::sync::Arc;

use half::{bf16, f16};
use serde::{Deserialize, Serialize};

use crate::error::Error;

/// The dtypes a steermap container may declare (§2.2.5).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum Dtype {
    /// bool
    BOOL,
    /// u8
    U8,
    /// i8
    I8,
    /// u16
    U16,
    /// i16
    I16,
    /// IEEE half
    F16,
    /// bfloat16
    BF16,
    /// u32
    U32,
    /// i32
    I32,
    /// f32
    F32,
    /// u64
    U64,
    /// i64
    I64,
    /// f64
    F64,
}

impl Dtype {
    /// Every dtype of §2.2.5, in the spec's order.
    pub const ALL: [Dtype; 13] = [
        Dtype::BOOL,
        Dtype::U8,
        Dtype::I8,
        Dtype::U16,
        Dtype::I16,
        Dtype::F16,
        Dtype::BF16,
        Dtype::U32,
        Dtype::I32,
        Dtype::F32,
        Dtype::U64,
        Dtype::I64,
        Dtype::F64,
    ];

    /// The safetensors header string.
    pub const fn as_str(self) -> &'static str {
        match self {
            Dtype::BOOL => "BOOL",
            Dtype::U8 => "U8",
            Dtype::I8 => "I8",
            Dtype::U16 => "U16",
            Dtype::I16 => "I16",
            Dtype::F16 => "F16",
            Dtype::BF16 => "BF16",
            Dtype::U32 => "U32",
            Dtype::I32 => "I32",
            Dtype::F32 => "F32",
            Dtype::U64 => "U64",
            Dtype::I64 => "I64",
            Dtype::F64 => "F64",
        }
    }

    /// Parses a safetensors header dtype string (only the §2.2.5 list).
    pub fn from_name(s: &str) -> Option<Dtype> {
        Dtype::ALL.iter().copied().find(|d| d.as_str() == s)
    }

    /// Bytes per element.
    pub const fn size(self) -> u64 {
        match self {
            Dtype::BOOL | Dtype::U8 | Dtype::I8 => 1,
            Dtype::U16 | Dtype::I16 | Dtype::F16 | Dtype::BF16 => 2,
            Dtype::U32 | Dtype::I32 | Dtype::F32 => 4,
            Dtype::U64 | Dtype::I64 | Dtype::F64 => 8,
        }
    }

    pub(crate) fn to_safetensors(self) -> safetensors::Dtype {
        match self {
            Dtype::BOOL => safetensors::Dtype::BOOL,
            Dtype::U8 => safetensors::Dtype::U8,
            Dtype::I8 => safetensors::Dtype::I8,
            Dtype::U16 => safetensors::Dtype::U16,
            Dtype::I16 => safetensors::Dtype::I16,
            Dtype::F16 => safetensors::Dtype::F16,
            Dtype::BF16 => safetensors::Dtype::BF16,
            Dtype::U32 => safetensors::Dtype::U32,
            Dtype::I32 => safetensors::Dtype::I32,
            Dtype::F32 => safetensors::Dtype::F32,
            Dtype::U64 => safetensors::Dtype::U64,
            Dtype::I64 => safetensors::Dtype::I64,
            Dtype::F64 => safetensors::Dtype::F64,
        }
    }
}

impl core::fmt::Display for Dtype {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Decoded element values of a [`Tensor`].
#[derive(Debug, Clone, PartialEq)]
pub enum TensorData {
    /// F32, F16 or BF16 values converted exactly to f32. Shared, so that a prepared runtime and
    /// the artifact hold the (large) sample matrices once.
    F32(Arc<[f32]>),
    /// I64 values (sparse plan indices).
    I64(Vec<i64>),
    /// U8 values (masks written by tools; never part of an artifact).
    U8(Vec<u8>),
}

/// A decoded tensor of an artifact: its stored dtype, shape and values.
///
/// Floating-point tensors hold f32 values; for F16/BF16 storage the values are exactly
/// representable in the stored dtype, so writing them back is lossless.
#[derive(Debug, Clone, PartialEq)]
pub struct Tensor {
    dtype: Dtype,
    shape: Vec<usize>,
    data: TensorData,
}

impl Tensor {
    /// An F32 tensor. Fails with `shape_mismatch` when `values.len()` ≠ product(shape).
    pub fn f32(shape: Vec<usize>, values: Vec<f32>) -> Result<Tensor, Error> {
        Tensor::float(Dtype::F32, shape, values)
    }

    /// A floating-point tensor stored as `dtype` (F32, F16 or BF16); values are rounded to
    /// `dtype` (round-to-nearest-even) so the tensor holds exactly what will be stored.
    pub fn float(dtype: Dtype, shape: Vec<usize>, mut values: Vec<f32>) -> Result<Tensor, Error> {
        check_len(&shape, values.len())?;
        match dtype {
            Dtype::F32 => {}
            Dtype::F16 => values
                .iter_mut()
                .for_each(|v| *v = f16::from_f32(*v).to_f32()),
            Dtype::BF16 => values
                .iter_mut()
                .for_each(|v| *v = bf16::from_f32(*v).to_f32()),
            other => {
                return Err(Error::dtype_mismatch(format!(
                    "a floating-point tensor cannot be stored as {other}"
                )));
            }
        }
        Ok(Tensor {
            dtype,
            shape,
            data: TensorData::F32(values.into()),
        })
    }

    /// An I64 tensor.
    pub fn i64(shape: Vec<usize>, values: Vec<i64>) -> Result<Tensor, Error> {
        check_len(&shape, values.len())?;
        Ok(Tensor {
            dtype: Dtype::I64,
            shape,
            data: TensorData::I64(values),
        })
    }

    /// A U8 tensor (tool outputs such as `apply`'s steered mask).
    pub fn u8(shape: Vec<usize>, values: Vec<u8>) -> Result<Tensor, Error> {
        check_len(&shape, values.len())?;
        Ok(Tensor {
            dtype: Dtype::U8,
            shape,
            data: TensorData::U8(values),
        })
    }

    /// A float tensor over already-rounded shared values (the caller guarantees
    /// `values.len()` = product(shape) and that the values are exact in `dtype`).
    pub(crate) fn from_shared(dtype: Dtype, shape: Vec<usize>, values: Arc<[f32]>) -> Tensor {
        Tensor {
            dtype,
            shape,
            data: TensorData::F32(values),
        }
    }

    /// A 1-D F32 tensor `[len]` (always a valid shape).
    pub(crate) fn f32_vector(values: &[f32]) -> Tensor {
        Tensor::from_shared(Dtype::F32, vec![values.len()], Arc::from(values))
    }

    /// A 1-D I64 tensor `[len]` (always a valid shape).
    pub(crate) fn i64_vector(values: &[i64]) -> Tensor {
        Tensor {
            dtype: Dtype::I64,
            shape: vec![values.len()],
            data: TensorData::I64(values.to_vec()),
        }
    }

    /// The stored dtype.
    pub fn dtype(&self) -> Dtype {
        self.dtype
    }

    /// The shape.
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    /// The decoded values.
    pub fn data(&self) -> &TensorData {
        &self.data
    }

    /// The values as f32, when floating point.
    pub fn as_f32(&self) -> Option<&[f32]> {
        match &self.data {
            TensorData::F32(v) => Some(v),
            TensorData::I64(_) | TensorData::U8(_) => None,
        }
    }

    /// The values as i64, when integer.
    pub fn as_i64(&self) -> Option<&[i64]> {
        match &self.data {
            TensorData::I64(v) => Some(v),
            TensorData::F32(_) | TensorData::U8(_) => None,
        }
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        match &self.data {
            TensorData::F32(v) => v.len(),
            TensorData::I64(v) => v.len(),
            TensorData::U8(v) => v.len(),
        }
    }

    /// Whether the tensor has no elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Decodes the little-endian bytes of an F32, F16, BF16, I64 or U8 tensor (F16/BF16
    /// converted exactly to f32). `bytes.len()` must be product(shape) × size(dtype), else
    /// `shape_mismatch`; other dtypes give `dtype_mismatch`.
    pub fn from_le_bytes(dtype: Dtype, shape: Vec<usize>, bytes: &[u8]) -> Result<Tensor, Error> {
        let expected = shape
            .iter()
            .try_fold(1usize, |a, &b| a.checked_mul(b))
            .and_then(|n| usize::try_from(dtype.size()).ok()?.checked_mul(n));
        if expected != Some(bytes.len()) {
            return Err(Error::shape_mismatch(format!(
                "tensor of shape {shape:?} and dtype {dtype} needs {} bytes, got {}",
                expected.map_or_else(|| "an overflowing number of".to_owned(), |e| e.to_string()),
                bytes.len()
            )));
        }
        if let Some(values) = decode_floats(dtype, bytes) {
            return Ok(Tensor {
                dtype,
                shape,
                data: TensorData::F32(values),
            });
        }
        let data = match dtype {
            Dtype::I64 => TensorData::I64(
                bytes
                    .chunks_exact(8)
                    .map(|c| i64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
                    .collect(),
            ),
            Dtype::U8 => TensorData::U8(bytes.to_vec()),
            other => {
                return Err(Error::dtype_mismatch(format!(
                    "steermap never decodes {other} tensors"
                )));
            }
        };
        Ok(Tensor { dtype, shape, data })
    }

    /// Encodes the values little-endian in the stored dtype.
    pub fn to_le_bytes(&self) -> Vec<u8> {
        match (&self.data, self.dtype) {
            (TensorData::F32(v), Dtype::F16) => v
                .iter()
                .flat_map(|x| f16::from_f32(*x).to_bits().to_le_bytes())
                .collect(),
            (TensorData::F32(v), Dtype::BF16) => v
                .iter()
                .flat_map(|x| bf16::from_f32(*x).to_bits().to_le_bytes())
                .collect(),
            (TensorData::F32(v), _) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            (TensorData::I64(v), _) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            (TensorData::U8(v), _) => v.clone(),
        }
    }
}

/// The f32 values of little-endian F32/F16/BF16 bytes (F16/BF16 converted exactly); `None`
/// for any other dtype.
pub(crate) fn decode_floats(dtype: Dtype, bytes: &[u8]) -> Option<Arc<[f32]>> {
    let halves = |to_f32: fn(u16) -> f32| -> Arc<[f32]> {
        bytes
            .chunks_exact(2)
            .map(|c| to_f32(u16::from_le_bytes([c[0], c[1]])))
            .collect()
    };
    match dtype {
        Dtype::F32 => Some(
            bytes
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
        ),
        Dtype::F16 => Some(halves(|b| f16::from_bits(b).to_f32())),
        Dtype::BF16 => Some(halves(|b| bf16::from_bits(b).to_f32())),
        _ => None,
    }
}

/// Little-endian f32 values of `bytes` (a trailing partial value is ignored).
pub fn f32s_from_le(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

/// A row-major float matrix `[rows, cols]` of an artifact (`source`, `image`, `target`, plan
/// factors): its stored dtype and its values, exact in f32 and shared (see [`TensorData::F32`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Matrix {
    dtype: Dtype,
    rows: usize,
    cols: usize,
    values: Arc<[f32]>,
}

impl Matrix {
    /// The caller guarantees `values.len()` = rows × cols.
    pub(crate) fn new(dtype: Dtype, rows: usize, cols: usize, values: Arc<[f32]>) -> Matrix {
        Matrix {
            dtype,
            rows,
            cols,
            values,
        }
    }

    /// The stored dtype (F32, F16 or BF16).
    pub fn dtype(&self) -> Dtype {
        self.dtype
    }

    /// Number of rows (n, k, …).
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Number of columns (d, k or r).
    pub fn cols(&self) -> usize {
        self.cols
    }

    /// The values, row-major.
    pub fn values(&self) -> &[f32] {
        &self.values
    }

    /// Row `i` (empty when out of range).
    pub fn row(&self, i: usize) -> &[f32] {
        self.values
            .get(i * self.cols..(i + 1) * self.cols)
            .unwrap_or(&[])
    }

    /// The shared values (no copy).
    pub(crate) fn shared(&self) -> Arc<[f32]> {
        Arc::clone(&self.values)
    }

    /// The matrix as a tensor (shares the values).
    pub fn to_tensor(&self) -> Tensor {
        Tensor::from_shared(self.dtype, vec![self.rows, self.cols], self.shared())
    }
}

fn check_len(shape: &[usize], len: usize) -> Result<(), Error> {
    let expected = shape.iter().try_fold(1usize, |a, &b| a.checked_mul(b));
    if expected != Some(len) {
        return Err(Error::shape_mismatch(format!(
            "tensor of shape {shape:?} needs {} values, got {len}",
            expected.map_or_else(|| "an overflowing number of".to_owned(), |e| e.to_string())
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn half_round_trip_is_exact() {
        let vals = vec![0.1f32, -2.5, 65504.0, 1e-7, 3.0];
        for dt in [Dtype::F16, Dtype::BF16, Dtype::F32] {
            let t = Tensor::float(dt, vec![5], vals.clone()).unwrap();
            let bytes = t.to_le_bytes();
            assert_eq!(bytes.len() as u64, 5 * dt.size());
            let back = Tensor::from_le_bytes(dt, vec![5], &bytes).unwrap();
            assert_eq!(back, t);
        }
        let t = Tensor::float(Dtype::F16, vec![1], vec![0.1]).unwrap();
        assert_eq!(t.as_f32().unwrap()[0], f16::from_f32(0.1).to_f32());
    }

    #[test]
    fn length_checked() {
        assert!(Tensor::f32(vec![2, 3], vec![0.0; 5]).is_err());
        assert!(Tensor::f32(vec![usize::MAX, 3], vec![]).is_err());
        assert!(Tensor::i64(vec![0], vec![]).is_ok());
        assert!(Tensor::float(Dtype::U8, vec![1], vec![1.0]).is_err());
        assert!(Tensor::from_le_bytes(Dtype::F32, vec![2], &[0; 9]).is_err());
        assert!(Tensor::from_le_bytes(Dtype::F32, vec![2], &[0; 8]).is_ok());
        assert!(Tensor::from_le_bytes(Dtype::U16, vec![1], &[0; 2]).is_err());
    }

    #[test]
    fn dtype_names() {
        for d in Dtype::ALL {
            assert_eq!(Dtype::from_name(d.as_str()), Some(d));
        }
        assert_eq!(Dtype::from_name("F8_E4M3"), None);
    }
}
