//! Error type and the stable error codes of spec §8.

use core::fmt;
use core::str::FromStr;

/// The stable error codes of spec §8, one per failure class.
///
/// [`ErrorCode::as_str`] gives the exact snake_case string of the spec; conformance vectors and
/// the CLI use those strings.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[non_exhaustive]
pub enum ErrorCode {
    /// `io`: the file could not be read or written (tools only).
    Io,
    /// `truncated`: file shorter than its own header says (§2.2).
    Truncated,
    /// `limit_exceeded`: a size beyond the configured limits (§2.2, §3, §4.3, §7).
    LimitExceeded,
    /// `invalid_header`: the safetensors header is malformed (§2.2).
    InvalidHeader,
    /// `invalid_offsets`: tensor offsets or sizes are inconsistent (§2.2).
    InvalidOffsets,
    /// `missing_manifest`: no `steermap` metadata key (§3.1).
    MissingManifest,
    /// `invalid_manifest`: manifest JSON, type or enumeration error (§3.1–§3.4).
    InvalidManifest,
    /// `unsupported_format`: `format` is not `steermap` (§3.2).
    UnsupportedFormat,
    /// `unsupported_version`: unknown major version (§3.2).
    UnsupportedVersion,
    /// `unsupported_feature`: unknown entry in `requires` (§3.2).
    UnsupportedFeature,
    /// `invalid_value`: a value outside its allowed range (§3.4, §4.3).
    InvalidValue,
    /// `missing_tensor`: a required tensor is absent (§4.3).
    MissingTensor,
    /// `dtype_mismatch`: a tensor has a dtype the spec does not allow there (§4.2, §4.3).
    DtypeMismatch,
    /// `shape_mismatch`: a tensor's shape disagrees with d, n, k, r (§4.3).
    ShapeMismatch,
    /// `non_finite`: NaN or Inf in a tensor (§4.3).
    NonFinite,
    /// `image_mismatch`: images disagree with the stored plan (§4.4, deep validation).
    ImageMismatch,
    /// `invalid_alpha`: α outside [0, 1] or not finite (§6.1).
    InvalidAlpha,
    /// `step_out_of_range`: m ≥ M (§6.1).
    StepOutOfRange,
    /// `hidden_size_mismatch`: block length ≠ n_tokens × d (§6.1).
    HiddenSizeMismatch,
    /// `token_out_of_range`: a selected token ≥ n_tokens (§6.1).
    TokenOutOfRange,
    /// `non_finite_input`: NaN or Inf in the block (§6.1).
    NonFiniteInput,
}

impl ErrorCode {
    /// Every code, in the order of the §8 table.
    pub const ALL: [ErrorCode; 21] = [
        ErrorCode::Io,
        ErrorCode::Truncated,
        ErrorCode::LimitExceeded,
        ErrorCode::InvalidHeader,
        ErrorCode::InvalidOffsets,
        ErrorCode::MissingManifest,
        ErrorCode::InvalidManifest,
        ErrorCode::UnsupportedFormat,
        ErrorCode::UnsupportedVersion,
        ErrorCode::UnsupportedFeature,
        ErrorCode::InvalidValue,
        ErrorCode::MissingTensor,
        ErrorCode::DtypeMismatch,
        ErrorCode::ShapeMismatch,
        ErrorCode::NonFinite,
        ErrorCode::ImageMismatch,
        ErrorCode::InvalidAlpha,
        ErrorCode::StepOutOfRange,
        ErrorCode::HiddenSizeMismatch,
        ErrorCode::TokenOutOfRange,
        ErrorCode::NonFiniteInput,
    ];

    /// The exact snake_case code string of spec §8.
    pub const fn as_str(self) -> &'static str {
        match self {
            ErrorCode::Io => "io",
            ErrorCode::Truncated => "truncated",
            ErrorCode::LimitExceeded => "limit_exceeded",
            ErrorCode::InvalidHeader => "invalid_header",
            ErrorCode::InvalidOffsets => "invalid_offsets",
            ErrorCode::MissingManifest => "missing_manifest",
            ErrorCode::InvalidManifest => "invalid_manifest",
            ErrorCode::UnsupportedFormat => "unsupported_format",
            ErrorCode::UnsupportedVersion => "unsupported_version",
            ErrorCode::UnsupportedFeature => "unsupported_feature",
            ErrorCode::InvalidValue => "invalid_value",
            ErrorCode::MissingTensor => "missing_tensor",
            ErrorCode::DtypeMismatch => "dtype_mismatch",
            ErrorCode::ShapeMismatch => "shape_mismatch",
            ErrorCode::NonFinite => "non_finite",
            ErrorCode::ImageMismatch => "image_mismatch",
            ErrorCode::InvalidAlpha => "invalid_alpha",
            ErrorCode::StepOutOfRange => "step_out_of_range",
            ErrorCode::HiddenSizeMismatch => "hidden_size_mismatch",
            ErrorCode::TokenOutOfRange => "token_out_of_range",
            ErrorCode::NonFiniteInput => "non_finite_input",
        }
    }
}

impl fmt::Display for ErrorCode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The string is not one of the §8 codes.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown steermap error code `{0}`")]
pub struct UnknownErrorCode(pub String);

impl FromStr for ErrorCode {
    type Err = UnknownErrorCode;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        ErrorCode::ALL
            .iter()
            .copied()
            .find(|c| c.as_str() == s)
            .ok_or_else(|| UnknownErrorCode(s.to_owned()))
    }
}

/// A steermap error: a stable [`ErrorCode`] plus a human-readable message saying what failed and
/// where (tensor name, field path, expected vs actual).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{message}")]
pub struct Error {
    code: ErrorCode,
    message: String,
}

impl Error {
    /// Builds an error from a code and a message.
    pub fn new(code: ErrorCode, message: impl Into<String>) -> Self {
        Error {
            code,
            message: message.into(),
        }
    }

    /// The stable §8 code.
    pub fn code(&self) -> ErrorCode {
        self.code
    }

    /// The human-readable message (without the code).
    pub fn message(&self) -> &str {
        &self.message
    }
}

macro_rules! ctor {
    ($($name:ident => $code:ident),* $(,)?) => {
        impl Error {
            $(
                #[doc = concat!("An error with code [`ErrorCode::", stringify!($code), "`].")]
                pub fn $name(message: impl Into<String>) -> Self {
                    Error::new(ErrorCode::$code, message)
                }
            )*
        }
    };
}

ctor! {
    io => Io,
    truncated => Truncated,
    limit_exceeded => LimitExceeded,
    invalid_header => InvalidHeader,
    invalid_offsets => InvalidOffsets,
    missing_manifest => MissingManifest,
    invalid_manifest => InvalidManifest,
    unsupported_format => UnsupportedFormat,
    unsupported_version => UnsupportedVersion,
    unsupported_feature => UnsupportedFeature,
    invalid_value => InvalidValue,
    missing_tensor => MissingTensor,
    dtype_mismatch => DtypeMismatch,
    shape_mismatch => ShapeMismatch,
    non_finite => NonFinite,
    image_mismatch => ImageMismatch,
    invalid_alpha => InvalidAlpha,
    step_out_of_range => StepOutOfRange,
    hidden_size_mismatch => HiddenSizeMismatch,
    token_out_of_range => TokenOutOfRange,
    non_finite_input => NonFiniteInput,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_round_trip_and_match_spec_table() {
        let expected = [
            "io",
            "truncated",
            "limit_exceeded",
            "invalid_header",
            "invalid_offsets",
            "missing_manifest",
            "invalid_manifest",
            "unsupported_format",
            "unsupported_version",
            "unsupported_feature",
            "invalid_value",
            "missing_tensor",
            "dtype_mismatch",
            "shape_mismatch",
            "non_finite",
            "image_mismatch",
            "invalid_alpha",
            "step_out_of_range",
            "hidden_size_mismatch",
            "token_out_of_range",
            "non_finite_input",
        ];
        for (code, s) in ErrorCode::ALL.iter().zip(expected) {
            assert_eq!(code.as_str(), s);
            assert_eq!(s.parse::<ErrorCode>(), Ok(*code));
        }
        assert!("nope".parse::<ErrorCode>().is_err());
    }

    #[test]
    fn error_displays_message_and_keeps_code() {
        let e = Error::shape_mismatch("steps.0.source: expected [n, 4], got [3, 5]");
        assert_eq!(e.code(), ErrorCode::ShapeMismatch);
        assert_eq!(e.to_string(), "steps.0.source: expected [n, 4], got [3, 5]");
    }
}
