//! A shared library that is not an ecovla plugin: it exports a C function, but not the
//! `ecovla_plugin_entry_v1` entry point. The loader must answer "entry point not found".

/// Some unrelated export, so the library is a valid, non-empty shared object.
#[no_mangle]
pub extern "C" fn not_an_ecovla_plugin() -> u32 {
    42
}
