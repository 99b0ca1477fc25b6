/*
 * Example of the steermap C API (include/steermap.h).
 *
 *   apply ARTIFACT            load + deep-validate ARTIFACT, print its manifest, steer a zero
 *                             block at step 0 with the default alpha and print what was steered
 *   apply --script FILE       run the commands of FILE (the test driver's format, one per line):
 *     load DEEP PATH                      load PATH (DEEP 1: also deep validation); prints
 *                                         "ok D M T" or "error CODE"
 *     call STEP N_TOKENS ALPHA LEN IN OUT apply to the LEN floats of the raw f32 file IN; writes
 *                                         the block after the call to OUT; prints
 *                                         "ok COUNT I1 I2 ..." or "error CODE"
 *
 * Build: cc -std=c11 -Icapi/include capi/examples/apply.c -Ltarget/release -lsteermap_capi
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "steermap.h"

static int fail(const char *what) {
    fprintf(stderr, "%s: %s: %s\n", what, steermap_last_error_code(), steermap_last_error_message());
    return 1;
}

/* The simple use: load, validate, prepare, apply once. */
static int demo(const char *path) {
    steermap_artifact *artifact = NULL;
    if (steermap_artifact_from_path(path, &artifact) != STEERMAP_STATUS_OK) return fail("load");
    if (steermap_artifact_validate_deep(artifact) != STEERMAP_STATUS_OK) {
        steermap_artifact_free(artifact);
        return fail("deep validation");
    }
    char *manifest = NULL;
    if (steermap_artifact_manifest_json(artifact, &manifest) == STEERMAP_STATUS_OK) {
        printf("manifest: %s\n", manifest);
        steermap_string_free(manifest);
    }
    steermap_prepared *prepared = NULL;
    steermap_status status = steermap_prepared_new(artifact, &prepared);
    steermap_artifact_free(artifact); /* the prepared runtime does not borrow it */
    if (status != STEERMAP_STATUS_OK) return fail("prepare");

    size_t d = steermap_prepared_hidden_size(prepared), t = steermap_prepared_num_tokens(prepared);
    size_t *tokens = malloc(t * sizeof *tokens), *steered = malloc(t * sizeof *steered);
    steermap_scratch *scratch = NULL;
    int rc = 1;
    if (tokens && steered && steermap_prepared_tokens(prepared, tokens, t) == STEERMAP_STATUS_OK &&
        steermap_scratch_new(prepared, &scratch) == STEERMAP_STATUS_OK) {
        size_t n_tokens = tokens[t - 1] + 1, n = 0;
        float *hidden = calloc(n_tokens * d, sizeof *hidden);
        if (hidden && steermap_apply(prepared, scratch, 0, hidden, n_tokens * d, n_tokens,
                                     steermap_prepared_default_alpha(prepared), steered, t,
                                     &n) == STEERMAP_STATUS_OK) {
            printf("step 0: %zu of %zu selected tokens steered\n", n, t);
            rc = 0;
        } else {
            rc = fail("apply");
        }
        free(hidden);
    } else {
        rc = fail("prepare");
    }
    steermap_scratch_free(scratch);
    steermap_prepared_free(prepared);
    free(tokens);
    free(steered);
    return rc;
}

/* Reads `len` floats from `path` (len may be 0). */
static float *read_floats(const char *path, size_t len) {
    float *buf = malloc((len ? len : 1) * sizeof *buf);
    FILE *f = fopen(path, "rb");
    if (!buf || !f || fread(buf, sizeof *buf, len, f) != len) {
        if (f) fclose(f);
        free(buf);
        return NULL;
    }
    fclose(f);
    return buf;
}

static int write_floats(const char *path, const float *buf, size_t len) {
    FILE *f = fopen(path, "wb");
    if (!f) return -1;
    size_t w = fwrite(buf, sizeof *buf, len, f);
    return fclose(f) == 0 && w == len ? 0 : -1;
}

static int script(FILE *in) {
    steermap_prepared *prepared = NULL;
    steermap_scratch *scratch = NULL;
    size_t *steered = NULL, cap = 0;
    char line[8192], a[4096], b[4096], alpha_text[64];
    int rc = 0;
    while (fgets(line, sizeof line, in)) {
        unsigned long long step, n_tokens, len;
        int deep;
        if (sscanf(line, "load %d %4095s", &deep, a) == 2) {
            steermap_scratch_free(scratch);
            steermap_prepared_free(prepared);
            scratch = NULL;
            prepared = NULL;
            steermap_artifact *artifact = NULL;
            steermap_status s = steermap_artifact_from_path(a, &artifact);
            if (s == STEERMAP_STATUS_OK && deep) s = steermap_artifact_validate_deep(artifact);
            if (s == STEERMAP_STATUS_OK) s = steermap_prepared_new(artifact, &prepared);
            steermap_artifact_free(artifact);
            if (s == STEERMAP_STATUS_OK) s = steermap_scratch_new(prepared, &scratch);
            if (s != STEERMAP_STATUS_OK) {
                printf("error %s\n", steermap_last_error_code());
                continue;
            }
            cap = steermap_prepared_num_tokens(prepared);
            free(steered);
            steered = malloc((cap ? cap : 1) * sizeof *steered);
            printf("ok %zu %zu %zu\n", steermap_prepared_hidden_size(prepared),
                   steermap_prepared_num_steps(prepared), cap);
        } else if (sscanf(line, "call %llu %llu %63s %llu %4095s %4095s", &step, &n_tokens,
                          alpha_text, &len, a, b) == 6) {
            float alpha = strtof(alpha_text, NULL); /* "nan" parses to NaN */
            float *hidden = read_floats(a, (size_t)len);
            if (!hidden) {
                fprintf(stderr, "cannot read %s\n", a);
                rc = 1;
                break;
            }
            size_t n = 0;
            steermap_status s = steermap_apply(prepared, scratch, (size_t)step, hidden, (size_t)len,
                                               (size_t)n_tokens, alpha, steered, cap, &n);
            if (s == STEERMAP_STATUS_OK) {
                printf("ok %zu", n);
                for (size_t i = 0; i < n; i++) printf(" %zu", steered[i]);
                printf("\n");
            } else {
                printf("error %s\n", steermap_last_error_code());
            }
            if (write_floats(b, hidden, (size_t)len) != 0) {
                fprintf(stderr, "cannot write %s\n", b);
                rc = 1;
            }
            free(hidden);
        } else if (line[0] != '\n' && line[0] != '#') {
            fprintf(stderr, "bad script line: %s", line);
            rc = 1;
            break;
        }
        fflush(stdout);
    }
    steermap_scratch_free(scratch);
    steermap_prepared_free(prepared);
    free(steered);
    return rc;
}

int main(int argc, char **argv) {
    if (argc == 3 && strcmp(argv[1], "--script") == 0) {
        FILE *in = strcmp(argv[2], "-") == 0 ? stdin : fopen(argv[2], "r");
        if (!in) {
            perror(argv[2]);
            return 2;
        }
        int rc = script(in);
        if (in != stdin) fclose(in);
        return rc;
    }
    if (argc == 2) return demo(argv[1]);
    fprintf(stderr, "usage: %s ARTIFACT | --script FILE   (steermap %s)\n", argv[0], steermap_version());
    return 2;
}
