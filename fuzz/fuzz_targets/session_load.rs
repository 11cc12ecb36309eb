//! Session text must load or give a clear error, never panic.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use piezo_workbench::session::Session;

fuzz_target!(|data: &[u8]| {
    if let Ok(text) = std::str::from_utf8(data) {
        let _ = Session::from_json(text, Path::new("fuzz.json"));
    }
});
