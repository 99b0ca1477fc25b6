//! The safetensors container (spec §2): ordered structural checks and the deterministic writer.
//!
//! Reading performs every §2.2 check itself, in spec order, before anything sized by the header
//! is allocated (§2.3). That the `safetensors` crate accepts every file we accept is a property
//! checked by the fuzz target and the property tests, not on every load.
//! Writing uses `safetensors::serialize`, so the tensor layout is the library's own ordering
//! (§9).

use std::borrow::{Borrow, Cow};
use std::collections::{BTreeMap, HashMap};

use serde_json::Value;

use crate::error::Error;
use crate::json::describe;
use crate::limits::Limits;
use crate::tensor::{Dtype, Tensor};

/// The metadata key holding the manifest (§3.1).
pub(crate) const MANIFEST_KEY: &str = "steermap";

/// One tensor entry of a checked header.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct TensorEntry {
    /// Declared dtype.
    pub(crate) dtype: Dtype,
    /// Declared shape (each dimension fits in the file, see §2.3).
    pub(crate) shape: Vec<u64>,
    /// Byte range within the data buffer.
    pub(crate) begin: usize,
    /// End of the byte range (exclusive).
    pub(crate) end: usize,
}

/// A structurally valid container (§2.2 passed): header metadata, tensor entries and data.
#[derive(Debug, Clone)]
pub(crate) struct Container<'a> {
    /// `__metadata__`, if present.
    pub(crate) metadata: Option<BTreeMap<String, String>>,
    /// Tensor entries by name.
    pub(crate) tensors: BTreeMap<String, TensorEntry>,
    /// The data buffer (file minus length prefix and header).
    pub(crate) buffer: &'a [u8],
}

impl<'a> Container<'a> {
    /// Performs the §2.2 checks (and the §7 `max_file_bytes` limit) in spec order.
    pub(crate) fn parse(bytes: &'a [u8], limits: &Limits) -> Result<Container<'a>, Error> {
        let file_len = bytes.len() as u64;
        if file_len > limits.max_file_bytes {
            return Err(Error::limit_exceeded(format!(
                "file is {file_len} bytes, max_file_bytes is {}",
                limits.max_file_bytes
            )));
        }
        // 1.
        let Some(prefix) = bytes.first_chunk::<8>() else {
            return Err(Error::truncated(format!(
                "file is {file_len} bytes, shorter than the 8-byte header length"
            )));
        };
        let n = u64::from_le_bytes(*prefix);
        // 2.
        if n > limits.max_header_bytes {
            return Err(Error::limit_exceeded(format!(
                "header length N = {n} exceeds max_header_bytes {}",
                limits.max_header_bytes
            )));
        }
        // 3.
        let header_end = n.checked_add(8).filter(|&e| e <= file_len).ok_or_else(|| {
            Error::truncated(format!(
                "header length N = {n} needs {} bytes, file has {file_len}",
                u128::from(n) + 8
            ))
        })?;
        let header_end = usize::try_from(header_end)
            .map_err(|_| Error::truncated("header end does not fit in memory"))?;
        let header = bytes
            .get(8..header_end)
            .ok_or_else(|| Error::truncated("header extends past the end of the file"))?;
        let buffer = bytes
            .get(header_end..)
            .ok_or_else(|| Error::truncated("header extends past the end of the file"))?;

        // 4.
        let text = core::str::from_utf8(header)
            .map_err(|e| Error::invalid_header(format!("header is not valid UTF-8: {e}")))?;
        if !text.starts_with('{') {
            return Err(Error::invalid_header(
                "header does not start with `{` (not a JSON object)",
            ));
        }
        // 4. and 5., while parsing (§2.4): each member is checked as soon as it is parsed, so
        // the header is never held as one JSON tree (memory stays linear in the tensor count).
        let mut metadata: Option<BTreeMap<String, String>> = None;
        let mut tensors: BTreeMap<String, RawEntry> = BTreeMap::new();
        crate::json::parse_object_streaming(text, |name, entry| {
            if name == "__metadata__" {
                if metadata.is_some() {
                    return Err(Error::invalid_header(
                        "header JSON has the key \"__metadata__\" twice (duplicate keys are rejected, §2.4)",
                    ));
                }
                let Value::Object(map) = entry else {
                    return Err(Error::invalid_header(
                        "__metadata__ is not an object of string values",
                    ));
                };
                let mut out = BTreeMap::new();
                for (k, v) in map {
                    let Value::String(s) = v else {
                        return Err(Error::invalid_header(format!(
                            "__metadata__[{k:?}] is not a string"
                        )));
                    };
                    out.insert(k, s);
                }
                metadata = Some(out);
                return Ok(());
            }
            let raw = parse_entry(&name, &entry)?;
            if tensors.contains_key(&name) {
                return Err(Error::invalid_header(format!(
                    "header JSON has the tensor {name:?} twice (duplicate keys are rejected, §2.4)"
                )));
            }
            tensors.insert(name, raw);
            Ok(())
        })
        .map_err(|e| match e {
            Ok(e) => e,
            Err(msg) => Error::invalid_header(format!("header is not strict JSON (§2.4): {msg}")),
        })?;

        // 6.
        let mut order: Vec<(&String, &RawEntry)> = tensors.iter().collect();
        order.sort_by_key(|(_, e)| (e.2, e.3));
        let mut pos = 0u64;
        for (name, (dtype, shape, begin, end)) in &order {
            if *begin != pos {
                return Err(Error::invalid_offsets(if pos == 0 {
                    format!("tensor {name:?}: first tensor starts at {begin}, expected 0")
                } else {
                    format!(
                        "tensor {name:?}: starts at {begin}, but the previous tensor ends at {pos} ({})",
                        if *begin > pos { "gap" } else { "overlap" }
                    )
                }));
            }
            let expected = shape
                .iter()
                .try_fold(1u64, |a, &b| a.checked_mul(b))
                .and_then(|elems| elems.checked_mul(dtype.size()))
                .ok_or_else(|| {
                    Error::invalid_offsets(format!(
                        "tensor {name:?}: byte size of shape {shape:?} × {dtype} overflows"
                    ))
                })?;
            if end - begin != expected {
                return Err(Error::invalid_offsets(format!(
                    "tensor {name:?}: data_offsets [{begin}, {end}] hold {} bytes, shape {shape:?} of {dtype} needs {expected}",
                    end - begin
                )));
            }
            pos = *end;
        }
        let buffer_len = buffer.len() as u64;
        if pos != buffer_len {
            return Err(Error::invalid_offsets(format!(
                "tensors end at byte {pos} of the buffer, but the buffer is {buffer_len} bytes"
            )));
        }

        // Every range now lies in the buffer, so these conversions cannot fail.
        let mut checked = BTreeMap::new();
        for (name, (dtype, shape, begin, end)) in tensors {
            let begin = usize::try_from(begin).map_err(|_| {
                Error::invalid_offsets(format!("tensor {name:?}: offset overflows"))
            })?;
            let end = usize::try_from(end).map_err(|_| {
                Error::invalid_offsets(format!("tensor {name:?}: offset overflows"))
            })?;
            checked.insert(
                name,
                TensorEntry {
                    dtype,
                    shape,
                    begin,
                    end,
                },
            );
        }

        Ok(Container {
            metadata,
            tensors: checked,
            buffer,
        })
    }

    /// The manifest string of `__metadata__["steermap"]` (§3.1).
    pub(crate) fn manifest_str(&self) -> Result<&str, Error> {
        let meta = self
            .metadata
            .as_ref()
            .ok_or_else(|| Error::missing_manifest("the header has no __metadata__"))?;
        meta.get(MANIFEST_KEY).map(String::as_str).ok_or_else(|| {
            Error::missing_manifest(format!("__metadata__ has no {MANIFEST_KEY:?} key"))
        })
    }

    /// The raw bytes of a tensor.
    pub(crate) fn bytes_of(&self, entry: &TensorEntry) -> Result<&'a [u8], Error> {
        self.buffer
            .get(entry.begin..entry.end)
            .ok_or_else(|| Error::invalid_offsets("tensor range outside the buffer"))
    }
}

/// (dtype, shape, begin, end) as declared.
type RawEntry = (Dtype, Vec<u64>, u64, u64);

fn parse_entry(name: &str, entry: &Value) -> Result<RawEntry, Error> {
    let Value::Object(obj) = entry else {
        return Err(Error::invalid_header(format!(
            "tensor {name:?}: entry is not an object"
        )));
    };
    let dtype = match obj.get("dtype") {
        Some(Value::String(s)) => Dtype::from_name(s).ok_or_else(|| {
            Error::invalid_header(format!("tensor {name:?}: unknown dtype {s:?}"))
        })?,
        Some(_) => {
            return Err(Error::invalid_header(format!(
                "tensor {name:?}: dtype is not a string"
            )));
        }
        None => {
            return Err(Error::invalid_header(format!(
                "tensor {name:?}: dtype is missing"
            )));
        }
    };
    let shape = match obj.get("shape") {
        Some(Value::Array(dims)) => {
            let mut shape = Vec::with_capacity(dims.len());
            for (i, dim) in dims.iter().enumerate() {
                shape.push(dim.as_u64().ok_or_else(|| {
                    Error::invalid_header(format!(
                        "tensor {name:?}: shape[{i}] must be a non-negative integer literal, got {}",
                        describe(dim)
                    ))
                })?);
            }
            shape
        }
        Some(_) => {
            return Err(Error::invalid_header(format!(
                "tensor {name:?}: shape is not an array"
            )));
        }
        None => {
            return Err(Error::invalid_header(format!(
                "tensor {name:?}: shape is missing"
            )));
        }
    };
    let (begin, end) = match obj.get("data_offsets") {
        Some(Value::Array(o)) => match o.as_slice() {
            [b, e] => match (b.as_u64(), e.as_u64()) {
                (Some(b), Some(e)) if b <= e => (b, e),
                (Some(b), Some(e)) => {
                    return Err(Error::invalid_header(format!(
                        "tensor {name:?}: data_offsets [{b}, {e}] has begin > end"
                    )));
                }
                _ => {
                    let bad = if b.as_u64().is_none() { b } else { e };
                    return Err(Error::invalid_header(format!(
                        "tensor {name:?}: data_offsets must be non-negative integer literals, got {}",
                        describe(bad)
                    )));
                }
            },
            _ => {
                return Err(Error::invalid_header(format!(
                    "tensor {name:?}: data_offsets must have exactly two entries"
                )));
            }
        },
        Some(_) => {
            return Err(Error::invalid_header(format!(
                "tensor {name:?}: data_offsets is not an array"
            )));
        }
        None => {
            return Err(Error::invalid_header(format!(
                "tensor {name:?}: data_offsets is missing"
            )));
        }
    };
    Ok((dtype, shape, begin, end))
}

struct EncodedView {
    dtype: safetensors::Dtype,
    shape: Vec<usize>,
    bytes: Vec<u8>,
}

impl safetensors::View for &EncodedView {
    fn dtype(&self) -> safetensors::Dtype {
        self.dtype
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> Cow<'_, [u8]> {
        Cow::Borrowed(&self.bytes)
    }
    fn data_len(&self) -> usize {
        self.bytes.len()
    }
}

/// Writes a safetensors file (§2) with the given `__metadata__` and tensors, laid out by the
/// `safetensors` crate (sorted by dtype alignment, then name), so equal inputs give equal bytes.
pub fn write_safetensors<N: AsRef<str>, T: Borrow<Tensor>>(
    metadata: Option<BTreeMap<String, String>>,
    tensors: impl IntoIterator<Item = (N, T)>,
) -> Result<Vec<u8>, Error> {
    let encoded: Vec<(N, EncodedView)> = tensors
        .into_iter()
        .map(|(name, t)| {
            let t = t.borrow();
            (
                name,
                EncodedView {
                    dtype: t.dtype().to_safetensors(),
                    shape: t.shape().to_vec(),
                    bytes: t.to_le_bytes(),
                },
            )
        })
        .collect();
    let metadata: Option<HashMap<String, String>> = metadata.map(|m| m.into_iter().collect());
    safetensors::serialize(encoded.iter().map(|(n, v)| (n.as_ref(), v)), metadata)
        .map_err(|e| Error::io(format!("safetensors writer: {e}")))
}

/// Writes an artifact container whose only metadata entry is `steermap` = `manifest_json`
/// (§3.1, §9).
pub(crate) fn write<N: AsRef<str>, T: Borrow<Tensor>>(
    manifest_json: &str,
    tensors: impl IntoIterator<Item = (N, T)>,
) -> Result<Vec<u8>, Error> {
    let meta = BTreeMap::from([(MANIFEST_KEY.to_owned(), manifest_json.to_owned())]);
    write_safetensors(Some(meta), tensors)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::ErrorCode;

    fn file(header: &str, buffer: &[u8]) -> Vec<u8> {
        let mut out = (header.len() as u64).to_le_bytes().to_vec();
        out.extend_from_slice(header.as_bytes());
        out.extend_from_slice(buffer);
        out
    }

    fn code(bytes: &[u8]) -> ErrorCode {
        Container::parse(bytes, &Limits::default())
            .unwrap_err()
            .code()
    }

    #[test]
    fn length_and_truncation_order() {
        assert_eq!(code(b""), ErrorCode::Truncated);
        assert_eq!(code(&[1, 2, 3, 4, 5, 6, 7]), ErrorCode::Truncated);
        // N huge: limit before truncation
        assert_eq!(code(&u64::MAX.to_le_bytes()), ErrorCode::LimitExceeded);
        assert_eq!(code(&(16u64 << 20).to_le_bytes()), ErrorCode::Truncated);
        assert_eq!(
            code(&((16u64 << 20) + 1).to_le_bytes()),
            ErrorCode::LimitExceeded
        );
        let mut f = file("{}", b"");
        f.pop();
        assert_eq!(code(&f), ErrorCode::Truncated);
        let lim = Limits {
            max_file_bytes: 9,
            ..Limits::default()
        };
        assert_eq!(
            Container::parse(&file("{}", b""), &lim).unwrap_err().code(),
            ErrorCode::LimitExceeded
        );
    }

    #[test]
    fn header_syntax() {
        assert_eq!(code(&file("", b"")), ErrorCode::InvalidHeader);
        assert_eq!(code(&file(" {}", b"")), ErrorCode::InvalidHeader);
        assert_eq!(code(&file("[]", b"")), ErrorCode::InvalidHeader);
        assert_eq!(code(&file("{\"a\":", b"")), ErrorCode::InvalidHeader);
        let mut bad_utf8 = 3u64.to_le_bytes().to_vec();
        bad_utf8.extend_from_slice(&[b'{', 0xff, b'}']);
        assert_eq!(code(&bad_utf8), ErrorCode::InvalidHeader);
        assert!(Container::parse(&file("{}      ", b""), &Limits::default()).is_ok());
        assert_eq!(
            code(&file("{\"__metadata__\":{\"a\":1}}", b"")),
            ErrorCode::InvalidHeader
        );
        assert_eq!(
            code(&file("{\"__metadata__\":null}", b"")),
            ErrorCode::InvalidHeader
        );
        for entry in [
            "1",
            "{\"shape\":[],\"data_offsets\":[0,0]}",
            "{\"dtype\":\"F8_E4M3\",\"shape\":[],\"data_offsets\":[0,1]}",
            "{\"dtype\":\"F32\",\"shape\":[-1],\"data_offsets\":[0,0]}",
            "{\"dtype\":\"F32\",\"shape\":[1.0],\"data_offsets\":[0,4]}",
            "{\"dtype\":\"F32\",\"data_offsets\":[0,4]}",
            "{\"dtype\":\"F32\",\"shape\":[1],\"data_offsets\":[4,0]}",
            "{\"dtype\":\"F32\",\"shape\":[1],\"data_offsets\":[0]}",
            "{\"dtype\":\"F32\",\"shape\":[1]}",
        ] {
            let h = format!("{{\"t\":{entry}}}");
            assert_eq!(code(&file(&h, &[0; 4])), ErrorCode::InvalidHeader, "{h}");
        }
    }

    #[test]
    fn offsets() {
        let ok = "{\"a\":{\"dtype\":\"F32\",\"shape\":[1],\"data_offsets\":[0,4]},\"b\":{\"dtype\":\"U8\",\"shape\":[2],\"data_offsets\":[4,6]}}";
        let f = file(ok, &[0; 6]);
        let c = Container::parse(&f, &Limits::default()).unwrap();
        assert_eq!(c.tensors.len(), 2);
        assert_eq!(code(&file(ok, &[0; 7])), ErrorCode::InvalidOffsets);
        assert_eq!(code(&file(ok, &[0; 5])), ErrorCode::InvalidOffsets);
        let gap = "{\"a\":{\"dtype\":\"F32\",\"shape\":[1],\"data_offsets\":[0,4]},\"b\":{\"dtype\":\"U8\",\"shape\":[2],\"data_offsets\":[5,7]}}";
        assert_eq!(code(&file(gap, &[0; 7])), ErrorCode::InvalidOffsets);
        let not0 = "{\"a\":{\"dtype\":\"F32\",\"shape\":[1],\"data_offsets\":[2,6]}}";
        assert_eq!(code(&file(not0, &[0; 6])), ErrorCode::InvalidOffsets);
        let size = "{\"a\":{\"dtype\":\"F32\",\"shape\":[2],\"data_offsets\":[0,4]}}";
        assert_eq!(code(&file(size, &[0; 4])), ErrorCode::InvalidOffsets);
        let overflow =
            "{\"a\":{\"dtype\":\"F32\",\"shape\":[4294967296,4294967296],\"data_offsets\":[0,4]}}";
        assert_eq!(code(&file(overflow, &[0; 4])), ErrorCode::InvalidOffsets);
        let empty_first = "{\"z\":{\"dtype\":\"F32\",\"shape\":[0],\"data_offsets\":[0,0]},\"a\":{\"dtype\":\"F32\",\"shape\":[1],\"data_offsets\":[0,4]}}";
        assert!(Container::parse(&file(empty_first, &[0; 4]), &Limits::default()).is_ok());
    }

    #[test]
    fn missing_manifest() {
        let f1 = file("{}", b"");
        let c = Container::parse(&f1, &Limits::default()).unwrap();
        assert_eq!(
            c.manifest_str().unwrap_err().code(),
            ErrorCode::MissingManifest
        );
        let f2 = file("{\"__metadata__\":{\"x\":\"y\"}}", b"");
        let c = Container::parse(&f2, &Limits::default()).unwrap();
        assert_eq!(
            c.manifest_str().unwrap_err().code(),
            ErrorCode::MissingManifest
        );
    }

    #[test]
    fn writer_is_readable_and_deterministic() {
        let a = Tensor::f32(vec![2], vec![1.0, 2.0]).unwrap();
        let b = Tensor::i64(vec![1], vec![7]).unwrap();
        let bytes = write("{\"k\":1}", [("b", &b), ("a", &a)]).unwrap();
        let again = write("{\"k\":1}", [("a", &a), ("b", &b)]).unwrap();
        assert_eq!(bytes, again);
        let c = Container::parse(&bytes, &Limits::default()).unwrap();
        assert_eq!(c.manifest_str().unwrap(), "{\"k\":1}");
        let e = &c.tensors["a"];
        assert_eq!(e.dtype, Dtype::F32);
        assert_eq!(c.bytes_of(e).unwrap(), &a.to_le_bytes()[..]);
        // 8-byte alignment of the header as in the safetensors library
        let n = u64::from_le_bytes(bytes[..8].try_into().unwrap());
        assert_eq!(n % 8, 0);
    }
}
