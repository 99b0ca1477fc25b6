//! The committed header `include/steermap.h` equals what cbindgen generates from `src/lib.rs`.
//! `STEERMAP_BLESS=1 cargo test -p steermap-capi --test header` rewrites it.

use std::path::Path;

#[test]
fn header_is_up_to_date() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"));
    let config = cbindgen::Config::from_file(dir.join("cbindgen.toml")).expect("cbindgen.toml");
    let bindings = cbindgen::Builder::new()
        .with_crate(dir)
        .with_config(config)
        .generate()
        .expect("cbindgen failed on capi/src/lib.rs");
    let mut generated = Vec::new();
    bindings.write(&mut generated);
    let generated = String::from_utf8(generated).expect("header is UTF-8");
    let path = dir.join("include/steermap.h");
    if std::env::var_os("STEERMAP_BLESS").is_some() {
        std::fs::write(&path, &generated).expect("write include/steermap.h");
        return;
    }
    let committed = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(
        committed == generated,
        "capi/include/steermap.h is out of date with capi/src/lib.rs; regenerate it with \
         `STEERMAP_BLESS=1 cargo test -p steermap-capi --test header` and commit it"
    );
}
