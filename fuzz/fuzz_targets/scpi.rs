//! What crosses the Red Pitaya link must never panic either end: the emulator's command
//! handling (network input) and the driver's reply parsers (binary blocks, lists).
#![no_main]

use std::cell::RefCell;
use std::time::Duration;

use libfuzzer_sys::fuzz_target;
use piezo_workbench::stage::redpitaya::emulator::{Board, EmulatorConfig};
use piezo_workbench::stage::redpitaya::scpi::{self, ByteOrder};
use piezo_workbench::stage::redpitaya::RedPitayaConfig;
use piezo_workbench::stage::SimStageConfig;

thread_local! {
    static BOARD: RefCell<Option<Board>> = const { RefCell::new(None) };
}

fuzz_target!(|data: &[u8]| {
    if let Ok(Some((h, len))) = scpi::block_header(data) {
        if let Some(payload) = data.get(h..h.saturating_add(len)) {
            let _ = scpi::decode_samples(payload, ByteOrder::Big);
        }
    }
    let text = String::from_utf8_lossy(data);
    let _ = scpi::parse_list(&text);
    BOARD.with(|b| {
        let mut b = b.borrow_mut();
        let board = b.get_or_insert_with(|| {
            Board::new(EmulatorConfig {
                stage: SimStageConfig::default(),
                wiring: RedPitayaConfig::default(),
                latency: Duration::ZERO,
                real_time: false,
            })
            .expect("default board")
        });
        for line in text.split("\r\n") {
            let _ = board.handle_line(line);
        }
    });
});
