// steermap.hpp: a header-only C++17 RAII wrapper of the steermap C API (steermap.h).
//
// Failures throw steermap::Error (code() is the spec §8 code string, status() the C status).
// Ownership follows the C API: Artifact, Prepared and Scratch own their handle and are
// move-only. Threads: one Prepared may be used by several threads at once for apply(), each
// with its own Scratch (see steermap.h).
//
//   auto artifact = steermap::Artifact::from_path("speed.steer.safetensors");
//   artifact.validate_deep();
//   steermap::Prepared prepared(artifact);
//   steermap::Scratch scratch(prepared);
//   std::vector<float> block(n_tokens * prepared.hidden_size());
//   std::vector<std::size_t> steered = prepared.apply(scratch, 0, block, n_tokens, 0.5f);
#ifndef STEERMAP_HPP
#define STEERMAP_HPP

#include <cstddef>
#include <cstdint>
#include <memory>
#include <stdexcept>
#include <string>
#include <vector>

#include "steermap.h"

namespace steermap {

// A failed call: the C API's status, code string and message.
class Error : public std::runtime_error {
  public:
    Error(steermap_status status, std::string code, const std::string &message)
        : std::runtime_error(code + ": " + message), status_(status), code_(std::move(code)) {}
    // The spec §8 code ("invalid_alpha", ...) or "invalid_argument" / "internal".
    const std::string &code() const noexcept { return code_; }
    steermap_status status() const noexcept { return status_; }

  private:
    steermap_status status_;
    std::string code_;
};

namespace detail {
inline void check(steermap_status status) {
    if (status != STEERMAP_STATUS_OK) {
        throw Error(status, steermap_last_error_code(), steermap_last_error_message());
    }
}
struct ArtifactFree {
    void operator()(steermap_artifact *p) const noexcept { steermap_artifact_free(p); }
};
struct PreparedFree {
    void operator()(steermap_prepared *p) const noexcept { steermap_prepared_free(p); }
};
struct ScratchFree {
    void operator()(steermap_scratch *p) const noexcept { steermap_scratch_free(p); }
};
struct StringFree {
    void operator()(char *p) const noexcept { steermap_string_free(p); }
};
}  // namespace detail

// A loaded, validated artifact (immutable; shareable between threads).
class Artifact {
  public:
    static Artifact from_path(const std::string &path) {
        steermap_artifact *p = nullptr;
        detail::check(steermap_artifact_from_path(path.c_str(), &p));
        return Artifact(p);
    }
    static Artifact from_bytes(const std::uint8_t *bytes, std::size_t len) {
        steermap_artifact *p = nullptr;
        detail::check(steermap_artifact_from_bytes(bytes, len, &p));
        return Artifact(p);
    }
    static Artifact from_bytes(const std::vector<std::uint8_t> &bytes) {
        return from_bytes(bytes.data(), bytes.size());
    }
    // Deep validation (spec §4.4); throws Error with code "image_mismatch".
    void validate_deep() const { detail::check(steermap_artifact_validate_deep(handle_.get())); }
    // The canonical manifest JSON.
    std::string manifest_json() const {
        char *s = nullptr;
        detail::check(steermap_artifact_manifest_json(handle_.get(), &s));
        std::unique_ptr<char, detail::StringFree> owned(s);
        return std::string(owned.get());
    }
    const steermap_artifact *get() const noexcept { return handle_.get(); }

  private:
    explicit Artifact(steermap_artifact *p) : handle_(p) {}
    std::unique_ptr<steermap_artifact, detail::ArtifactFree> handle_;
};

class Prepared;

// One caller's working memory for Prepared::apply (one per thread).
class Scratch {
  public:
    explicit Scratch(const Prepared &prepared);
    steermap_scratch *get() const noexcept { return handle_.get(); }

  private:
    std::unique_ptr<steermap_scratch, detail::ScratchFree> handle_;
};

// The prepared runtime (immutable; shareable between threads, each with its own Scratch).
class Prepared {
  public:
    explicit Prepared(const Artifact &artifact) {
        steermap_prepared *p = nullptr;
        detail::check(steermap_prepared_new(artifact.get(), &p));
        handle_.reset(p);
    }
    std::size_t hidden_size() const noexcept { return steermap_prepared_hidden_size(get()); }
    std::size_t num_steps() const noexcept { return steermap_prepared_num_steps(get()); }
    std::size_t num_tokens() const noexcept { return steermap_prepared_num_tokens(get()); }
    float default_alpha() const noexcept { return steermap_prepared_default_alpha(get()); }
    std::vector<std::size_t> tokens() const {
        std::vector<std::size_t> t(num_tokens());
        detail::check(steermap_prepared_tokens(get(), t.data(), t.size()));
        return t;
    }

    // Steers `hidden` (len floats, n_tokens x d) in place; writes the steered token positions
    // to `steered` (resized; reuse it to avoid allocating). Returns their number.
    std::size_t apply(Scratch &scratch, std::size_t step, float *hidden, std::size_t len,
                      std::size_t n_tokens, float alpha,
                      std::vector<std::size_t> &steered) const {
        steered.resize(num_tokens());
        std::size_t n = 0;
        detail::check(steermap_apply(get(), scratch.get(), step, hidden, len, n_tokens, alpha,
                                     steered.data(), steered.size(), &n));
        steered.resize(n);
        return n;
    }
    std::vector<std::size_t> apply(Scratch &scratch, std::size_t step, std::vector<float> &hidden,
                                   std::size_t n_tokens, float alpha) const {
        std::vector<std::size_t> steered;
        apply(scratch, step, hidden.data(), hidden.size(), n_tokens, alpha, steered);
        return steered;
    }
    const steermap_prepared *get() const noexcept { return handle_.get(); }

  private:
    std::unique_ptr<steermap_prepared, detail::PreparedFree> handle_;
};

inline Scratch::Scratch(const Prepared &prepared) {
    steermap_scratch *p = nullptr;
    detail::check(steermap_scratch_new(prepared.get(), &p));
    handle_.reset(p);
}

inline std::string version() { return steermap_version(); }

}  // namespace steermap

#endif  // STEERMAP_HPP
