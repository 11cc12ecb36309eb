//! The sweep importer must turn any bytes into a sweep or a clear error, never a panic,
//! with and without an explicit column mapping.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use piezo_workbench::sweep::{ColumnMap, ImportOptions, import_reader};

fuzz_target!(|data: &[u8]| {
    let path = Path::new("fuzz.csv");
    if let Ok(sweep) = import_reader(data, path, &ImportOptions::default()) {
        // Whatever loads is finite and consistent.
        for axis in [&sweep.x, &sweep.y].into_iter().flatten() {
            assert_eq!(axis.voltage_v.len(), axis.displacement_um.len());
            assert!(
                axis.voltage_v
                    .iter()
                    .chain(&axis.displacement_um)
                    .all(|v| v.is_finite())
            );
        }
        if let Some(t) = &sweep.t_s {
            assert!(t.windows(2).all(|w| w[1] > w[0]));
        }
    }
    let mapped = ImportOptions {
        columns: ColumnMap::parse("t=1,u=2,x=3").ok(),
    };
    let _ = import_reader(data, path, &mapped);
    // The mapping parser itself, on the same bytes.
    if let Ok(text) = std::str::from_utf8(data) {
        let _ = ColumnMap::parse(text);
    }
});
