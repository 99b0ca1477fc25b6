//! Reader limits of spec §7.

use serde::{Deserialize, Serialize};

/// Size limits a reader enforces (spec §7). [`Limits::default`] gives the spec defaults, which
/// conformance uses.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default)]
pub struct Limits {
    /// Longest accepted file, in bytes (checked before reading it).
    pub max_file_bytes: u64,
    /// Largest accepted safetensors header `N`, in bytes.
    pub max_header_bytes: u64,
    /// Longest accepted manifest string, in bytes (UTF-8).
    pub max_manifest_bytes: u64,
    /// Largest accepted `target.hidden_size` d.
    pub max_hidden_size: u64,
    /// Largest accepted `target.num_steps` M.
    pub max_num_steps: u64,
    /// Longest accepted `target.tokens` list.
    pub max_tokens: u64,
    /// Token indices MUST be below this.
    pub max_token_index: u64,
    /// Largest accepted n (source rows), k (target rows) or z (sparse plan entries).
    pub max_samples: u64,
    /// Largest accepted low-rank plan rank r.
    pub max_rank: u64,
}

impl Limits {
    /// The defaults of spec §7.
    pub const DEFAULT: Limits = Limits {
        max_file_bytes: 4 << 30,
        max_header_bytes: 16 << 20,
        max_manifest_bytes: 1 << 20,
        max_hidden_size: 65_536,
        max_num_steps: 1_024,
        max_tokens: 4_096,
        max_token_index: 65_536,
        max_samples: 1_048_576,
        max_rank: 65_536,
    };
}

impl Default for Limits {
    fn default() -> Self {
        Limits::DEFAULT
    }
}

/// Deepest nesting of JSON objects and arrays accepted in a header or manifest, the outermost
/// value being level 1 (spec §2.2.4, §3.1). Fixed by the spec, not configurable.
pub const MAX_JSON_DEPTH: usize = 64;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_match_spec_section_7() {
        let l = Limits::default();
        assert_eq!(l.max_file_bytes, 4 * 1024 * 1024 * 1024);
        assert_eq!(l.max_header_bytes, 16 * 1024 * 1024);
        assert_eq!(l.max_manifest_bytes, 1024 * 1024);
        assert_eq!(l.max_hidden_size, 65536);
        assert_eq!(l.max_num_steps, 1024);
        assert_eq!(l.max_tokens, 4096);
        assert_eq!(l.max_token_index, 65536);
        assert_eq!(l.max_samples, 1048576);
        assert_eq!(l.max_rank, 65536);
    }
}
