//! A plugin whose header reports a plugin ABI version this host does not speak. Its vtable
//! pointer is null: the loader must refuse it on the version alone, before touching the
//! vtable.

use std::ffi::c_char;

use ecovla_plugin::abi::{PluginHeader, ECOVLA_PLUGIN_ABI_VERSION, ECOVLA_VERSION_NUL};

/// What this plugin claims to speak: the next ABI version.
pub const CLAIMED_ABI_VERSION: u32 = ECOVLA_PLUGIN_ABI_VERSION + 1;

static HEADER: PluginHeader = PluginHeader {
    abi_version: CLAIMED_ABI_VERSION,
    ecovla_version: ECOVLA_VERSION_NUL.as_ptr() as *const c_char,
    vtable: std::ptr::null(),
};

#[no_mangle]
pub extern "C" fn ecovla_plugin_entry_v1() -> *const PluginHeader {
    &HEADER
}
