//! Helpers the headless GUI tests share.

use std::time::{Duration, Instant};

use egui_kittest::Harness;
use piezo_workbench::gui::WorkbenchApp;

/// Steps frames until `done` holds or the timeout passes (the worker answers on its own
/// thread, so results arrive a few frames later).
pub fn step_until(
    h: &mut Harness<'static, WorkbenchApp>,
    timeout: Duration,
    done: impl Fn(&WorkbenchApp) -> bool,
) -> bool {
    let end = Instant::now() + timeout;
    while Instant::now() < end {
        h.step();
        if done(h.state()) {
            return true;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    false
}
