//! WebAssembly bindings for steermap (being built: see issue 3).
