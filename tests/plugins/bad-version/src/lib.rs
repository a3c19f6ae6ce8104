//! A plugin with the right ABI version that claims to be built against another ecovla
//! version. Its vtable pointer is null: the loader must refuse it on the version alone,
//! before touching the vtable.

use std::ffi::c_char;

use ecovla_plugin::abi::{PluginHeader, ECOVLA_PLUGIN_ABI_VERSION};

/// The ecovla version this plugin claims.
pub const CLAIMED_ECOVLA_VERSION: &str = "0.0.0-other";

static HEADER: PluginHeader = PluginHeader {
    abi_version: ECOVLA_PLUGIN_ABI_VERSION,
    ecovla_version: c"0.0.0-other".as_ptr() as *const c_char,
    vtable: std::ptr::null(),
};

#[no_mangle]
pub extern "C" fn ecovla_plugin_entry_v1() -> *const PluginHeader {
    &HEADER
}
