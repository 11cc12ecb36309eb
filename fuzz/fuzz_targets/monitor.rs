//! PyRPL's monitor protocol must never panic either end: the server's request parsing
//! (network input, served over any register map) and the client's reply handling.
#![no_main]

use std::collections::HashMap;
use std::io::{Cursor, Read, Write};

use libfuzzer_sys::fuzz_target;
use piezo_workbench::stage::pyrpl::monitor::{serve, MonitorClient, MonitorError, RegisterBus};

#[derive(Default)]
struct Memory(HashMap<u32, u32>);

impl RegisterBus for Memory {
    fn read(&mut self, address: u32) -> Result<u32, MonitorError> {
        Ok(self.0.get(&address).copied().unwrap_or(address))
    }
    fn write(&mut self, address: u32, value: u32) -> Result<(), MonitorError> {
        if self.0.len() < 4096 {
            self.0.insert(address, value);
        }
        Ok(())
    }
}

/// Input from the fuzzer; output to nowhere.
struct Link(Cursor<Vec<u8>>);

impl Read for Link {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        self.0.read(buf)
    }
}

impl Write for Link {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

fuzz_target!(|data: &[u8]| {
    let mut link = Link(Cursor::new(data.to_vec()));
    let _ = serve(&mut link, &mut Memory::default());
    let mut client = MonitorClient::new(Link(Cursor::new(data.to_vec())));
    let address = data.first().map_or(0, |&b| u32::from(b) * 4);
    let _ = client.reads(address, data.len() % 64);
    let _ = client.write(address, 1);
});
