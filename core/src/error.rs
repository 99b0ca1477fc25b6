//! Error type and the stable error codes of spec §8.

use core::fmt;
use core::str::FromStr;

/// Writes the §8 catalogue once: each row gives the variant, its constructor on [`Error`], the
/// code string, the spec clauses that raise it and the meaning, all as in the §8 table (a test
/// compares them with `spec/SPEC.md`). Everything else about codes is generated from it.
macro_rules! error_codes {
    ($($variant:ident, $ctor:ident, $code:literal, $clause:literal, $meaning:literal;)*) => {
        /// The stable error codes of spec §8, one per failure class.
        ///
        /// [`ErrorCode::as_str`] gives the exact snake_case string of the spec; conformance
        /// vectors and the CLI use those strings.
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
        #[non_exhaustive]
        pub enum ErrorCode {
            $(
                #[doc = concat!("`", $code, "` (", $clause, "): ", $meaning, ".")]
                $variant,
            )*
        }

        impl ErrorCode {
            /// Every code, in the order of the §8 table.
            pub const ALL: &'static [ErrorCode] = &[$(ErrorCode::$variant),*];

            /// The exact snake_case code string of spec §8.
            pub const fn as_str(self) -> &'static str {
                match self {
                    $(ErrorCode::$variant => $code,)*
                }
            }

            /// The "raised by" column of §8: the clauses that raise it (`tools` for `io`).
            pub const fn clause(self) -> &'static str {
                match self {
                    $(ErrorCode::$variant => $clause,)*
                }
            }

            /// The "meaning" column of §8.
            pub const fn description(self) -> &'static str {
                match self {
                    $(ErrorCode::$variant => $meaning,)*
                }
            }
        }

        impl Error {
            $(
                #[doc = concat!("An error with code [`ErrorCode::", stringify!($variant), "`].")]
                pub fn $ctor(message: impl Into<String>) -> Self {
                    Error::new(ErrorCode::$variant, message)
                }
            )*
        }
    };
}

error_codes! {
    Io, io, "io", "tools", "the file could not be read or written";
    Truncated, truncated, "truncated", "§2.2",
        "file shorter than 8 bytes or than 8 + N (a cut-off tensor buffer is `invalid_offsets`, §2.2.6)";
    LimitExceeded, limit_exceeded, "limit_exceeded", "§2.2, §3, §4.3, §7",
        "a size beyond the configured limits";
    InvalidHeader, invalid_header, "invalid_header", "§2.2", "the safetensors header is malformed";
    InvalidOffsets, invalid_offsets, "invalid_offsets", "§2.2",
        "tensor offsets or sizes are inconsistent";
    MissingManifest, missing_manifest, "missing_manifest", "§3.1", "no `steermap` metadata key";
    InvalidManifest, invalid_manifest, "invalid_manifest", "§3.1–§3.4",
        "manifest JSON, type or enumeration error";
    UnsupportedFormat, unsupported_format, "unsupported_format", "§3.2",
        "`format` is not `steermap`";
    UnsupportedVersion, unsupported_version, "unsupported_version", "§3.2",
        "unknown major version";
    UnsupportedFeature, unsupported_feature, "unsupported_feature", "§3.2",
        "unknown entry in `requires`";
    InvalidValue, invalid_value, "invalid_value", "§3.4, §4.3", "a value outside its allowed range";
    MissingTensor, missing_tensor, "missing_tensor", "§4.3", "a required tensor is absent";
    DtypeMismatch, dtype_mismatch, "dtype_mismatch", "§4.2, §4.3",
        "a tensor has a dtype the spec does not allow there";
    ShapeMismatch, shape_mismatch, "shape_mismatch", "§4.3",
        "a tensor's shape disagrees with d, n, k, r";
    NonFinite, non_finite, "non_finite", "§4.3", "NaN or Inf in a tensor";
    ImageMismatch, image_mismatch, "image_mismatch", "§4.4",
        "images disagree with the stored plan (deep validation)";
    InvalidAlpha, invalid_alpha, "invalid_alpha", "§6.1", "α outside [0, 1] or not finite";
    StepOutOfRange, step_out_of_range, "step_out_of_range", "§6.1", "m ≥ M";
    HiddenSizeMismatch, hidden_size_mismatch, "hidden_size_mismatch", "§6.1",
        "block length ≠ n_tokens × d";
    TokenOutOfRange, token_out_of_range, "token_out_of_range", "§6.1",
        "a selected token ≥ n_tokens";
    NonFiniteInput, non_finite_input, "non_finite_input", "§6.1", "NaN or Inf in the block";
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
        assert_eq!(ErrorCode::ALL.len(), expected.len());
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
