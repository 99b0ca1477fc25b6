//! C ABI of the steermap runtime. The header `include/steermap.h` is generated from this file
//! by cbindgen (`capi/cbindgen.toml`) and committed; `tests/header.rs` checks it is current.
//!
//! Every doc comment on an exported item becomes the header's documentation, so the rules for
//! C callers are written here.

// An FFI crate cannot avoid `unsafe`: exported symbols need `#[unsafe(no_mangle)]`, and the
// caller's pointers must be turned into references. The workspace denies `unsafe_code`; it is
// allowed for this crate only. Every pointer is read through the four helpers below (each one
// `unsafe` block with its SAFETY argument) after a NULL, alignment and length check, and every
// entry point runs inside `catch_unwind`, so no panic crosses the FFI boundary.
#![allow(unsafe_code)]
#![warn(missing_docs)]

use std::cell::RefCell;
use std::ffi::{CStr, CString, c_char};
use std::panic::{AssertUnwindSafe, catch_unwind};

use steermap::{Artifact, Error, ErrorCode, Limits, Prepared, Scratch};

/// Status returned by every fallible function: `STEERMAP_STATUS_OK` (0) on success, otherwise
/// the failure's code. The values 1–21 are the error codes of spec §8 in the order of its table;
/// the numbers are stable (new codes get new numbers). On failure, `steermap_last_error_code()`
/// gives the same code as its spec string and `steermap_last_error_message()` says what failed.
#[repr(i32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Status {
    /// Success.
    Ok = 0,
    /// `io`: the file could not be read.
    Io = 1,
    /// `truncated` (§2.2).
    Truncated = 2,
    /// `limit_exceeded` (§2.2, §3, §4.3, §7).
    LimitExceeded = 3,
    /// `invalid_header` (§2.2).
    InvalidHeader = 4,
    /// `invalid_offsets` (§2.2).
    InvalidOffsets = 5,
    /// `missing_manifest` (§3.1).
    MissingManifest = 6,
    /// `invalid_manifest` (§3.1–§3.4).
    InvalidManifest = 7,
    /// `unsupported_format` (§3.2).
    UnsupportedFormat = 8,
    /// `unsupported_version` (§3.2).
    UnsupportedVersion = 9,
    /// `unsupported_feature` (§3.2).
    UnsupportedFeature = 10,
    /// `invalid_value` (§3.4, §4.3).
    InvalidValue = 11,
    /// `missing_tensor` (§4.3).
    MissingTensor = 12,
    /// `dtype_mismatch` (§4.2, §4.3).
    DtypeMismatch = 13,
    /// `shape_mismatch` (§4.3).
    ShapeMismatch = 14,
    /// `non_finite` (§4.3).
    NonFinite = 15,
    /// `image_mismatch` (§4.4, deep validation).
    ImageMismatch = 16,
    /// `invalid_alpha` (§6.1): α outside [0, 1] or not finite.
    InvalidAlpha = 17,
    /// `step_out_of_range` (§6.1).
    StepOutOfRange = 18,
    /// `hidden_size_mismatch` (§6.1): `hidden_len != n_tokens * d`.
    HiddenSizeMismatch = 19,
    /// `token_out_of_range` (§6.1).
    TokenOutOfRange = 20,
    /// `non_finite_input` (§6.1): NaN or Inf in the block.
    NonFiniteInput = 21,
    /// `invalid_argument` (this ABI, not the spec): a NULL or misaligned pointer, a length that
    /// cannot be a buffer, an output buffer too small, a path that is not a valid C string.
    InvalidArgument = 100,
    /// `internal` (this ABI): a bug in steermap (a caught panic). Please report it.
    Internal = 101,
    /// `unknown` (this ABI): a spec code newer than this header; its string is in
    /// `steermap_last_error_code()`.
    Unknown = 102,
}

impl Status {
    fn of(code: ErrorCode) -> Status {
        match code {
            ErrorCode::Io => Status::Io,
            ErrorCode::Truncated => Status::Truncated,
            ErrorCode::LimitExceeded => Status::LimitExceeded,
            ErrorCode::InvalidHeader => Status::InvalidHeader,
            ErrorCode::InvalidOffsets => Status::InvalidOffsets,
            ErrorCode::MissingManifest => Status::MissingManifest,
            ErrorCode::InvalidManifest => Status::InvalidManifest,
            ErrorCode::UnsupportedFormat => Status::UnsupportedFormat,
            ErrorCode::UnsupportedVersion => Status::UnsupportedVersion,
            ErrorCode::UnsupportedFeature => Status::UnsupportedFeature,
            ErrorCode::InvalidValue => Status::InvalidValue,
            ErrorCode::MissingTensor => Status::MissingTensor,
            ErrorCode::DtypeMismatch => Status::DtypeMismatch,
            ErrorCode::ShapeMismatch => Status::ShapeMismatch,
            ErrorCode::NonFinite => Status::NonFinite,
            ErrorCode::ImageMismatch => Status::ImageMismatch,
            ErrorCode::InvalidAlpha => Status::InvalidAlpha,
            ErrorCode::StepOutOfRange => Status::StepOutOfRange,
            ErrorCode::HiddenSizeMismatch => Status::HiddenSizeMismatch,
            ErrorCode::TokenOutOfRange => Status::TokenOutOfRange,
            ErrorCode::NonFiniteInput => Status::NonFiniteInput,
            _ => Status::Unknown,
        }
    }

    /// The code string: the spec's for 1–21, this ABI's otherwise.
    fn name(self) -> &'static CStr {
        match self {
            Status::Ok => c"ok",
            Status::Io => c"io",
            Status::Truncated => c"truncated",
            Status::LimitExceeded => c"limit_exceeded",
            Status::InvalidHeader => c"invalid_header",
            Status::InvalidOffsets => c"invalid_offsets",
            Status::MissingManifest => c"missing_manifest",
            Status::InvalidManifest => c"invalid_manifest",
            Status::UnsupportedFormat => c"unsupported_format",
            Status::UnsupportedVersion => c"unsupported_version",
            Status::UnsupportedFeature => c"unsupported_feature",
            Status::InvalidValue => c"invalid_value",
            Status::MissingTensor => c"missing_tensor",
            Status::DtypeMismatch => c"dtype_mismatch",
            Status::ShapeMismatch => c"shape_mismatch",
            Status::NonFinite => c"non_finite",
            Status::ImageMismatch => c"image_mismatch",
            Status::InvalidAlpha => c"invalid_alpha",
            Status::StepOutOfRange => c"step_out_of_range",
            Status::HiddenSizeMismatch => c"hidden_size_mismatch",
            Status::TokenOutOfRange => c"token_out_of_range",
            Status::NonFiniteInput => c"non_finite_input",
            Status::InvalidArgument => c"invalid_argument",
            Status::Internal => c"internal",
            Status::Unknown => c"unknown",
        }
    }
}

/// A loaded, validated artifact (spec §2–§4.3). Immutable: the `const` functions may be called
/// on one artifact from several threads at once. Free with `steermap_artifact_free`.
#[derive(Debug)]
pub struct SteermapArtifact(Artifact);

/// The prepared runtime of one artifact (gate constants, nearest-neighbour indexes). Immutable
/// and thread-safe: one prepared handle may be used by several threads at once for
/// `steermap_apply`, provided each thread passes its own scratch. It does not borrow the
/// artifact (the artifact may be freed first). Free with `steermap_prepared_free`.
#[derive(Debug)]
pub struct SteermapPrepared(Prepared);

/// One caller's working memory for `steermap_apply`. Not thread-safe: use one scratch per
/// thread (it may move between threads, but two calls must never use it at the same time).
/// Free with `steermap_scratch_free`.
#[derive(Debug)]
pub struct SteermapScratch(Scratch);

struct LastError {
    code: &'static CStr,
    /// An owned code string for a spec code newer than this ABI (`Status::Unknown`).
    unknown_code: Option<CString>,
    message: CString,
}

thread_local! {
    static LAST_ERROR: RefCell<LastError> = RefCell::new(LastError {
        code: c"",
        unknown_code: None,
        message: CString::default(),
    });
}

/// A failure on its way to C: the status and the message.
struct Failure {
    status: Status,
    code: Option<String>,
    message: String,
}

impl Failure {
    fn arg(message: impl Into<String>) -> Failure {
        Failure {
            status: Status::InvalidArgument,
            code: None,
            message: message.into(),
        }
    }
}

impl From<Error> for Failure {
    fn from(e: Error) -> Failure {
        let status = Status::of(e.code());
        Failure {
            status,
            code: (status == Status::Unknown).then(|| e.code().as_str().to_owned()),
            message: e.message().to_owned(),
        }
    }
}

fn record(f: Failure) -> Status {
    // A message cannot hold NUL in C; cut it there.
    let mut bytes = f.message.into_bytes();
    if let Some(p) = bytes.iter().position(|&b| b == 0) {
        bytes.truncate(p);
    }
    let message = CString::new(bytes).unwrap_or_default();
    let unknown_code = f.code.and_then(|c| CString::new(c).ok());
    LAST_ERROR.with(|e| {
        if let Ok(mut e) = e.try_borrow_mut() {
            *e = LastError {
                code: f.status.name(),
                unknown_code,
                message,
            };
        }
    });
    f.status
}

/// Runs one entry point: its failures (and panics) are recorded as the thread's last error.
fn guard(f: impl FnOnce() -> Result<(), Failure>) -> Status {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(Ok(())) => Status::Ok,
        Ok(Err(failure)) => record(failure),
        Err(panic) => {
            let what = panic
                .downcast_ref::<&str>()
                .map(|s| (*s).to_owned())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_default();
            record(Failure {
                status: Status::Internal,
                code: None,
                message: format!("internal error (panic) in steermap: {what}"),
            })
        }
    }
}

/// For functions that cannot fail but must not unwind: `fallback` on a panic.
fn quiet<R>(fallback: R, f: impl FnOnce() -> R) -> R {
    catch_unwind(AssertUnwindSafe(f)).unwrap_or(fallback)
}

// --- The only places where caller pointers are dereferenced. ---

/// `len` elements at `ptr`, checked for NULL (allowed only when `len` is 0), alignment and a
/// total size that fits `isize`.
///
/// # Safety
/// A non-NULL `ptr` must point to `len` initialised `T` that stay valid and are not written by
/// anyone else during the call.
unsafe fn slice_in<'a, T>(ptr: *const T, len: usize, what: &str) -> Result<&'a [T], Failure> {
    check_buffer(ptr, len, what)?;
    if len == 0 {
        return Ok(&[]);
    }
    // SAFETY: `ptr` is non-NULL, aligned, and `len * size_of::<T>() <= isize::MAX` (checked
    // above); the caller guarantees it points to `len` valid `T` not mutated during the call.
    Ok(unsafe { std::slice::from_raw_parts(ptr, len) })
}

/// As [`slice_in`], writable.
///
/// # Safety
/// A non-NULL `ptr` must point to `len` initialised `T`, valid for writes and not accessed by
/// anyone else during the call.
unsafe fn slice_out<'a, T>(ptr: *mut T, len: usize, what: &str) -> Result<&'a mut [T], Failure> {
    check_buffer(ptr, len, what)?;
    if len == 0 {
        return Ok(&mut []);
    }
    // SAFETY: as in `slice_in`, and the caller guarantees exclusive access for the call.
    Ok(unsafe { std::slice::from_raw_parts_mut(ptr, len) })
}

/// The object behind a handle from this library.
///
/// # Safety
/// A non-NULL `ptr` must be a live handle of this type (from its `_new`/`_from_*` function,
/// not yet freed), not freed during the call.
unsafe fn handle<'a, T>(ptr: *const T, what: &str) -> Result<&'a T, Failure> {
    // SAFETY: the caller guarantees a non-NULL `ptr` is a live `Box<T>` made by this library.
    unsafe { ptr.as_ref() }.ok_or_else(|| Failure::arg(format!("{what} is NULL")))
}

/// As [`handle`], exclusive.
///
/// # Safety
/// As [`handle`], and no other call may use the handle at the same time.
unsafe fn handle_mut<'a, T>(ptr: *mut T, what: &str) -> Result<&'a mut T, Failure> {
    // SAFETY: the caller guarantees a live `Box<T>` made by this library, used by this call only.
    unsafe { ptr.as_mut() }.ok_or_else(|| Failure::arg(format!("{what} is NULL")))
}

/// Writes `value` to the output pointer `out`.
///
/// # Safety
/// A non-NULL `out` must be valid for writing one `T`.
unsafe fn put<T>(out: *mut T, value: T, what: &str) -> Result<(), Failure> {
    check_buffer(out, 1, what)?;
    // SAFETY: non-NULL and aligned (checked); the caller guarantees it is writable.
    unsafe { out.write(value) };
    Ok(())
}

/// Frees a handle made by `Box::into_raw`.
///
/// # Safety
/// `ptr` is NULL or a live handle of this type that nobody uses any more.
unsafe fn free_box<T>(ptr: *mut T) {
    if !ptr.is_null() {
        // SAFETY: the caller guarantees `ptr` came from `Box::into_raw` and is not used again.
        drop(unsafe { Box::from_raw(ptr) });
    }
}

fn check_buffer<T>(ptr: *const T, len: usize, what: &str) -> Result<(), Failure> {
    if ptr.is_null() {
        return if len == 0 {
            Ok(())
        } else {
            Err(Failure::arg(format!(
                "{what} is NULL but its length is {len}"
            )))
        };
    }
    if !ptr.is_aligned() {
        return Err(Failure::arg(format!(
            "{what} is not aligned to {} bytes",
            align_of::<T>()
        )));
    }
    let fits = len
        .checked_mul(size_of::<T>())
        .is_some_and(|b| b <= isize::MAX as usize && (ptr as usize).checked_add(b).is_some());
    if !fits {
        return Err(Failure::arg(format!(
            "{what}: length {len} cannot be a buffer"
        )));
    }
    Ok(())
}

fn boxed<T>(value: T) -> *mut T {
    Box::into_raw(Box::new(value))
}

// --- Errors and version. ---

/// The code of the calling thread's last failure, as a NUL-terminated string: the spec §8 code
/// (`"invalid_alpha"`, …) or this ABI's `"invalid_argument"`, `"internal"`; `""` if no call on
/// this thread has failed. Successful calls do not change it. The string is static or owned by
/// the library and stays valid until the next failing call on the same thread; never free it.
#[unsafe(no_mangle)]
pub extern "C" fn steermap_last_error_code() -> *const c_char {
    quiet(c"".as_ptr(), || {
        LAST_ERROR.with(|e| match e.try_borrow() {
            Ok(e) => e.unknown_code.as_deref().unwrap_or(e.code).as_ptr(),
            Err(_) => c"".as_ptr(),
        })
    })
}

/// The human-readable message of the calling thread's last failure (UTF-8, NUL-terminated;
/// `""` if none): what failed and where. Same lifetime as `steermap_last_error_code()`.
#[unsafe(no_mangle)]
pub extern "C" fn steermap_last_error_message() -> *const c_char {
    quiet(c"".as_ptr(), || {
        LAST_ERROR.with(|e| match e.try_borrow() {
            Ok(e) => e.message.as_ptr(),
            Err(_) => c"".as_ptr(),
        })
    })
}

/// The code string of a status value (`"ok"` for 0, `"unknown"` for a value that is not a
/// status). Static; never free it.
#[unsafe(no_mangle)]
pub extern "C" fn steermap_status_name(status: i32) -> *const c_char {
    let all = [
        Status::Ok,
        Status::Io,
        Status::Truncated,
        Status::LimitExceeded,
        Status::InvalidHeader,
        Status::InvalidOffsets,
        Status::MissingManifest,
        Status::InvalidManifest,
        Status::UnsupportedFormat,
        Status::UnsupportedVersion,
        Status::UnsupportedFeature,
        Status::InvalidValue,
        Status::MissingTensor,
        Status::DtypeMismatch,
        Status::ShapeMismatch,
        Status::NonFinite,
        Status::ImageMismatch,
        Status::InvalidAlpha,
        Status::StepOutOfRange,
        Status::HiddenSizeMismatch,
        Status::TokenOutOfRange,
        Status::NonFiniteInput,
        Status::InvalidArgument,
        Status::Internal,
        Status::Unknown,
    ];
    all.iter()
        .find(|s| **s as i32 == status)
        .unwrap_or(&Status::Unknown)
        .name()
        .as_ptr()
}

/// The library version (`"0.1.0"`, …), static; never free it.
#[unsafe(no_mangle)]
pub extern "C" fn steermap_version() -> *const c_char {
    const VERSION: &CStr =
        match CStr::from_bytes_with_nul(concat!(env!("CARGO_PKG_VERSION"), "\0").as_bytes()) {
            Ok(v) => v,
            Err(_) => c"",
        };
    VERSION.as_ptr()
}

// --- Artifacts. ---

/// Reads and fully validates (spec §2–§4.3, limits of §7) an artifact from `len` bytes at
/// `bytes`. The bytes are copied as needed; the caller keeps ownership of them. On success
/// `*out` receives a new artifact handle (free it with `steermap_artifact_free`); on failure
/// `*out` is set to NULL (when `out` is not NULL).
///
/// # Safety
/// `bytes` must point to `len` readable bytes (it may be NULL only when `len` is 0); `out` must
/// point to a writable `steermap_artifact *`.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn steermap_artifact_from_bytes(
    bytes: *const u8,
    len: usize,
    out: *mut *mut SteermapArtifact,
) -> Status {
    guard(|| {
        // SAFETY: the caller's contract above.
        unsafe { put(out, std::ptr::null_mut(), "out") }?;
        // SAFETY: the caller's contract above.
        let bytes = unsafe { slice_in(bytes, len, "bytes") }?;
        let artifact = Artifact::from_bytes(bytes)?;
        // SAFETY: checked writable above.
        unsafe { put(out, boxed(SteermapArtifact(artifact)), "out") }
    })
}

/// Reads and fully validates an artifact from the file at `path` (a NUL-terminated path: bytes
/// as the OS takes them on Unix, UTF-8 elsewhere). A file longer than the §7 `max_file_bytes`
/// fails with `limit_exceeded` before it is read; a file that cannot be read fails with `io`.
/// Otherwise as `steermap_artifact_from_bytes`.
///
/// # Safety
/// `path` must be a NUL-terminated string; `out` must point to a writable `steermap_artifact *`.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn steermap_artifact_from_path(
    path: *const c_char,
    out: *mut *mut SteermapArtifact,
) -> Status {
    guard(|| {
        // SAFETY: the caller's contract above.
        unsafe { put(out, std::ptr::null_mut(), "out") }?;
        if path.is_null() {
            return Err(Failure::arg("path is NULL"));
        }
        // SAFETY: non-NULL; the caller guarantees a NUL-terminated string.
        let path = unsafe { CStr::from_ptr(path) };
        let path = os_path(path)?;
        let limits = Limits::default();
        let io = |e: std::io::Error| Error::io(format!("{}: {e}", path.display()));
        let size = std::fs::metadata(&path).map_err(io)?.len();
        if size > limits.max_file_bytes {
            return Err(Error::limit_exceeded(format!(
                "{}: file is {size} bytes, max_file_bytes is {}",
                path.display(),
                limits.max_file_bytes
            ))
            .into());
        }
        let bytes = std::fs::read(&path).map_err(io)?;
        let artifact = Artifact::from_bytes_with_limits(&bytes, &limits)
            .map_err(|e| Error::new(e.code(), format!("{}: {}", path.display(), e.message())))?;
        // SAFETY: checked writable above.
        unsafe { put(out, boxed(SteermapArtifact(artifact)), "out") }
    })
}

#[cfg(unix)]
fn os_path(path: &CStr) -> Result<std::path::PathBuf, Failure> {
    use std::os::unix::ffi::OsStrExt;
    Ok(std::ffi::OsStr::from_bytes(path.to_bytes()).into())
}

#[cfg(not(unix))]
fn os_path(path: &CStr) -> Result<std::path::PathBuf, Failure> {
    path.to_str()
        .map(Into::into)
        .map_err(|_| Failure::arg("path is not valid UTF-8"))
}

/// Deep validation (spec §4.4): the stored images equal the barycentric projection of the
/// stored plan; `STEERMAP_STATUS_IMAGE_MISMATCH` otherwise. Succeeds at once for an artifact
/// without plan or target samples. May take time (it is proportional to the plan's size).
///
/// # Safety
/// `artifact` must be a live artifact handle (NULL gives `invalid_argument`).
#[unsafe(no_mangle)]
pub unsafe extern "C" fn steermap_artifact_validate_deep(
    artifact: *const SteermapArtifact,
) -> Status {
    guard(|| {
        // SAFETY: the caller's contract above.
        let artifact = unsafe { handle(artifact, "artifact") }?;
        Ok(artifact.0.validate_deep()?)
    })
}

/// The canonical manifest JSON (spec §9: compact, sorted keys) as a new NUL-terminated UTF-8
/// string in `*out`, owned by the caller: free it with `steermap_string_free`.
///
/// # Safety
/// `artifact` must be a live artifact handle; `out` must point to a writable `char *`.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn steermap_artifact_manifest_json(
    artifact: *const SteermapArtifact,
    out: *mut *mut c_char,
) -> Status {
    guard(|| {
        // SAFETY: the caller's contract above.
        unsafe { put(out, std::ptr::null_mut(), "out") }?;
        // SAFETY: the caller's contract above.
        let artifact = unsafe { handle(artifact, "artifact") }?;
        let json = CString::new(artifact.0.manifest_json())
            .map_err(|_| Failure::arg("the manifest JSON contains a NUL byte"))?;
        // SAFETY: checked writable above.
        unsafe { put(out, json.into_raw(), "out") }
    })
}

/// Frees a string returned by this library (`steermap_artifact_manifest_json`). NULL is a
/// no-op.
///
/// # Safety
/// `s` must be NULL or a string from this library not freed before.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn steermap_string_free(s: *mut c_char) {
    quiet((), || {
        if !s.is_null() {
            // SAFETY: the caller guarantees `s` came from `CString::into_raw` here.
            drop(unsafe { CString::from_raw(s) });
        }
    });
}

/// Frees an artifact. NULL is a no-op. Prepared handles made from it stay valid.
///
/// # Safety
/// `artifact` must be NULL or a live artifact handle that no other call is using.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn steermap_artifact_free(artifact: *mut SteermapArtifact) {
    // SAFETY: the caller's contract above.
    quiet((), || unsafe { free_box(artifact) });
}

// --- The runtime. ---

/// Prepares the runtime of `artifact` (gate constants, nearest-neighbour indexes) into a new
/// prepared handle in `*out` (free it with `steermap_prepared_free`). The prepared handle
/// shares the artifact's sample matrices by reference counting, so the artifact may be freed
/// right after.
///
/// # Safety
/// `artifact` must be a live artifact handle; `out` must point to a writable
/// `steermap_prepared *`.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn steermap_prepared_new(
    artifact: *const SteermapArtifact,
    out: *mut *mut SteermapPrepared,
) -> Status {
    guard(|| {
        // SAFETY: the caller's contract above.
        unsafe { put(out, std::ptr::null_mut(), "out") }?;
        // SAFETY: the caller's contract above.
        let artifact = unsafe { handle(artifact, "artifact") }?;
        let prepared = Prepared::new(&artifact.0);
        // SAFETY: checked writable above.
        unsafe { put(out, boxed(SteermapPrepared(prepared)), "out") }
    })
}

/// Frees a prepared handle. NULL is a no-op. Its scratches stay valid (they own their memory)
/// but can only be used with another prepared handle.
///
/// # Safety
/// `prepared` must be NULL or a live prepared handle that no thread is using any more.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn steermap_prepared_free(prepared: *mut SteermapPrepared) {
    // SAFETY: the caller's contract above.
    quiet((), || unsafe { free_box(prepared) });
}

/// The hidden size d (0 for NULL).
///
/// # Safety
/// `prepared` must be NULL or a live prepared handle.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn steermap_prepared_hidden_size(prepared: *const SteermapPrepared) -> usize {
    // SAFETY: the caller's contract above.
    quiet(0, || {
        unsafe { prepared.as_ref() }.map_or(0, |p| p.0.hidden_size())
    })
}

/// The number of flow-matching steps M (0 for NULL).
///
/// # Safety
/// `prepared` must be NULL or a live prepared handle.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn steermap_prepared_num_steps(prepared: *const SteermapPrepared) -> usize {
    // SAFETY: the caller's contract above.
    quiet(0, || {
        unsafe { prepared.as_ref() }.map_or(0, |p| p.0.num_steps())
    })
}

/// The number of selected tokens |T| (0 for NULL): the most steered indices one apply returns,
/// so the capacity `steermap_apply` needs.
///
/// # Safety
/// `prepared` must be NULL or a live prepared handle.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn steermap_prepared_num_tokens(prepared: *const SteermapPrepared) -> usize {
    // SAFETY: the caller's contract above.
    quiet(0, || {
        unsafe { prepared.as_ref() }.map_or(0, |p| p.0.tokens().len())
    })
}

/// Copies the selected tokens T (increasing) into `tokens[0..cap)`; `cap` must be at least
/// `steermap_prepared_num_tokens`.
///
/// # Safety
/// `prepared` must be a live prepared handle; `tokens` must point to `cap` writable `size_t`.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn steermap_prepared_tokens(
    prepared: *const SteermapPrepared,
    tokens: *mut usize,
    cap: usize,
) -> Status {
    guard(|| {
        // SAFETY: the caller's contract above.
        let prepared = unsafe { handle(prepared, "prepared") }?;
        let t = prepared.0.tokens();
        if cap < t.len() {
            return Err(Failure::arg(format!(
                "tokens holds {cap} values, {} needed",
                t.len()
            )));
        }
        // SAFETY: the caller's contract above.
        let out = unsafe { slice_out(tokens, cap, "tokens") }?;
        out[..t.len()].copy_from_slice(t);
        Ok(())
    })
}

/// The manifest's default α (NaN for NULL).
///
/// # Safety
/// `prepared` must be NULL or a live prepared handle.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn steermap_prepared_default_alpha(prepared: *const SteermapPrepared) -> f32 {
    // SAFETY: the caller's contract above.
    quiet(f32::NAN, || {
        unsafe { prepared.as_ref() }.map_or(f32::NAN, |p| p.0.default_alpha())
    })
}

/// A new scratch sized for `prepared` in `*out` (free it with `steermap_scratch_free`): the
/// only allocation an apply caller needs. Make one per thread.
///
/// # Safety
/// `prepared` must be a live prepared handle; `out` must point to a writable
/// `steermap_scratch *`.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn steermap_scratch_new(
    prepared: *const SteermapPrepared,
    out: *mut *mut SteermapScratch,
) -> Status {
    guard(|| {
        // SAFETY: the caller's contract above.
        unsafe { put(out, std::ptr::null_mut(), "out") }?;
        // SAFETY: the caller's contract above.
        let prepared = unsafe { handle(prepared, "prepared") }?;
        let scratch = prepared.0.scratch();
        // SAFETY: checked writable above.
        unsafe { put(out, boxed(SteermapScratch(scratch)), "out") }
    })
}

/// Frees a scratch. NULL is a no-op.
///
/// # Safety
/// `scratch` must be NULL or a live scratch handle that no call is using.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn steermap_scratch_free(scratch: *mut SteermapScratch) {
    // SAFETY: the caller's contract above.
    quiet((), || unsafe { free_box(scratch) });
}

/// Applies step `step` (0 ≤ step < M) to the block `hidden` of `hidden_len` floats
/// (`n_tokens × d`, token-major) in place with strength `alpha` ∈ [0, 1] (spec §6; pass
/// `steermap_prepared_default_alpha` for the manifest's default).
///
/// On success `*n_steered` receives the number of steered tokens and, when `steered` is not
/// NULL, `steered[0..*n_steered)` their positions in increasing order; `steered_cap` must then
/// be at least `steermap_prepared_num_tokens(prepared)` (checked before anything is changed).
/// On failure (§6.1 codes `invalid_alpha`, `step_out_of_range`, `hidden_size_mismatch`,
/// `token_out_of_range`, `non_finite_input`, in that order of checking, or `invalid_argument`)
/// the block is left unchanged and `*n_steered` is 0.
///
/// Allocates nothing once the scratch fits. Thread safety: concurrent calls may share
/// `prepared` but each needs its own `scratch` and its own `hidden` block.
///
/// # Safety
/// `prepared` and `scratch` must be live handles, `scratch` used by no other call at the same
/// time; `hidden` must point to `hidden_len` readable and writable floats (NULL only when
/// `hidden_len` is 0); `steered` must be NULL or point to `steered_cap` writable `size_t`;
/// `n_steered` must point to a writable `size_t`. The buffers must not overlap.
#[unsafe(no_mangle)]
#[allow(clippy::too_many_arguments)]
pub unsafe extern "C" fn steermap_apply(
    prepared: *const SteermapPrepared,
    scratch: *mut SteermapScratch,
    step: usize,
    hidden: *mut f32,
    hidden_len: usize,
    n_tokens: usize,
    alpha: f32,
    steered: *mut usize,
    steered_cap: usize,
    n_steered: *mut usize,
) -> Status {
    guard(|| {
        // SAFETY: the caller's contract above.
        unsafe { put(n_steered, 0, "n_steered") }?;
        // SAFETY: the caller's contract above.
        let prepared = unsafe { handle(prepared, "prepared") }?;
        // SAFETY: the caller's contract above.
        let scratch = unsafe { handle_mut(scratch, "scratch") }?;
        // SAFETY: the caller's contract above.
        let block = unsafe { slice_out(hidden, hidden_len, "hidden") }?;
        let out = if steered.is_null() {
            None
        } else {
            let need = prepared.0.tokens().len();
            if steered_cap < need {
                return Err(Failure::arg(format!(
                    "steered holds {steered_cap} indices, the artifact selects {need} tokens"
                )));
            }
            // SAFETY: the caller's contract above.
            Some(unsafe { slice_out(steered, steered_cap, "steered") }?)
        };
        let done = prepared
            .0
            .apply(&mut scratch.0, step, block, n_tokens, alpha)?;
        if let Some(out) = out {
            out[..done.len()].copy_from_slice(done);
        }
        // SAFETY: checked writable above.
        unsafe { put(n_steered, done.len(), "n_steered") }
    })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn every_spec_code_has_a_status_with_the_same_name() {
        for &code in ErrorCode::ALL {
            let s = Status::of(code);
            assert_ne!(s, Status::Unknown, "{code} has no status");
            assert_eq!(s.name().to_str().unwrap(), code.as_str());
            // SAFETY: a static string from the library.
            let name = unsafe { CStr::from_ptr(steermap_status_name(s as i32)) };
            assert_eq!(name.to_str().unwrap(), code.as_str());
        }
    }

    fn last() -> (String, String) {
        // SAFETY: library strings, valid until the next failure on this thread.
        unsafe {
            (
                CStr::from_ptr(steermap_last_error_code())
                    .to_string_lossy()
                    .into_owned(),
                CStr::from_ptr(steermap_last_error_message())
                    .to_string_lossy()
                    .into_owned(),
            )
        }
    }

    #[test]
    fn null_pointers_and_bad_lengths_are_errors() {
        let mut a: *mut SteermapArtifact = std::ptr::null_mut();
        // SAFETY: each call passes pointers the contract allows, or NULLs it must reject.
        unsafe {
            assert_eq!(
                steermap_artifact_from_bytes(std::ptr::null(), 5, &mut a),
                Status::InvalidArgument
            );
            assert!(a.is_null());
            assert_eq!(last().0, "invalid_argument");
            assert_eq!(
                steermap_artifact_from_bytes(std::ptr::null(), 0, std::ptr::null_mut()),
                Status::InvalidArgument
            );
            assert_eq!(
                steermap_artifact_from_bytes(std::ptr::null(), 0, &mut a),
                Status::Truncated
            );
            assert_eq!(last().0, "truncated");
            let bytes = [1u8, 2, 3];
            assert_eq!(
                steermap_artifact_from_bytes(bytes.as_ptr(), usize::MAX, &mut a),
                Status::InvalidArgument
            );
            assert_eq!(
                steermap_artifact_from_path(std::ptr::null(), &mut a),
                Status::InvalidArgument
            );
            assert_eq!(
                steermap_artifact_from_path(c"/nonexistent/x.steer".as_ptr(), &mut a),
                Status::Io
            );
            assert!(last().1.contains("/nonexistent/x.steer"));
            assert_eq!(
                steermap_artifact_validate_deep(std::ptr::null()),
                Status::InvalidArgument
            );
            let mut p: *mut SteermapPrepared = std::ptr::null_mut();
            assert_eq!(
                steermap_prepared_new(std::ptr::null(), &mut p),
                Status::InvalidArgument
            );
            let mut n = 7usize;
            assert_eq!(
                steermap_apply(
                    std::ptr::null(),
                    std::ptr::null_mut(),
                    0,
                    std::ptr::null_mut(),
                    0,
                    0,
                    0.5,
                    std::ptr::null_mut(),
                    0,
                    &mut n
                ),
                Status::InvalidArgument
            );
            assert_eq!(n, 0);
            assert_eq!(steermap_prepared_hidden_size(std::ptr::null()), 0);
            assert!(steermap_prepared_default_alpha(std::ptr::null()).is_nan());
            steermap_artifact_free(std::ptr::null_mut());
            steermap_prepared_free(std::ptr::null_mut());
            steermap_scratch_free(std::ptr::null_mut());
            steermap_string_free(std::ptr::null_mut());
        }
    }

    #[test]
    fn a_failure_is_per_thread() {
        let mut a: *mut SteermapArtifact = std::ptr::null_mut();
        // SAFETY: valid out pointer, empty buffer.
        let s = unsafe { steermap_artifact_from_bytes(std::ptr::null(), 0, &mut a) };
        assert_eq!(s, Status::Truncated);
        std::thread::spawn(|| assert_eq!(last().0, ""))
            .join()
            .unwrap();
        assert_eq!(last().0, "truncated");
    }
}
