//! The SCPI text conventions the Red Pitaya server uses, shared by the driver and the
//! emulator: CRLF-terminated lines, `;` between commands in one line, headers in short
//! or long form in any case, channel numbers as mnemonic suffixes (`SOUR1`, `ACQ:SOUR2`),
//! ASCII lists in braces (`{0.1,0.2}`), and IEEE 488.2 definite-length blocks (`#<d><len>
//! <bytes>`) for binary data.

/// Line terminator on the wire.
pub const TERMINATOR: &[u8] = b"\r\n";

/// Long-form mnemonics of the Red Pitaya command subset and their short forms. The
/// server accepts either (SCPI: the short form is the upper-case part of the long one).
const LONG_FORMS: &[(&str, &str)] = &[
    ("SOURCE", "SOUR"),
    ("TRACE", "TRAC"),
    ("FREQUENCY", "FREQ"),
    ("FIXED", "FIX"),
    ("BURST", "BURS"),
    ("STATE", "STAT"),
    ("NCYCLES", "NCYC"),
    ("OUTPUT", "OUTP"),
    ("TRIGGER", "TRIG"),
    ("INTERNAL", "INT"),
    ("ACQUIRE", "ACQ"),
    ("DECIMATION", "DEC"),
    ("FORMAT", "FORM"),
    ("UNITS", "UNIT"),
    ("START", "STAR"),
    ("STOP", "STOP"),
    ("SYSTEM", "SYST"),
    ("ERROR", "ERR"),
    ("COUNT", "COUN"),
    ("FUNCTION", "FUNC"),
    ("VOLTAGE", "VOLT"),
    ("OFFSET", "OFFS"),
    ("DELAY", "DLY"),
    ("ORDER", "ORD"),
    ("LATEST", "LAT"),
    ("RESET", "RST"),
];

/// One parsed command: canonical header (short forms, upper case, channel suffixes
/// removed), the channel suffix if any, whether it is a query, and its argument text.
#[derive(Debug, Clone, PartialEq)]
pub struct Parsed {
    /// E.g. `SOUR:TRAC:DATA:DATA`, `ACQ:SOUR:DATA`, `*IDN`.
    pub header: String,
    /// The first channel suffix in the header (`SOUR2` → 2).
    pub channel: Option<u8>,
    /// Ends in `?`.
    pub query: bool,
    /// Everything after the header, trimmed.
    pub args: String,
}

/// Canonical form of one mnemonic (without its numeric suffix).
fn canonical(word: &str) -> String {
    let upper = word.to_ascii_uppercase();
    LONG_FORMS
        .iter()
        .find(|(long, _)| *long == upper)
        .map_or(upper, |(_, short)| (*short).to_owned())
}

/// Parses one command (no `;`, no terminator).
pub fn parse(command: &str) -> Option<Parsed> {
    let command = command.trim();
    if command.is_empty() {
        return None;
    }
    let (head, args) = match command.find(char::is_whitespace) {
        Some(i) => (&command[..i], command[i..].trim()),
        None => (command, ""),
    };
    let (head, query) = match head.strip_suffix('?') {
        Some(h) => (h, true),
        None => (head, false),
    };
    let mut channel = None;
    let mut parts = Vec::new();
    for word in head.trim_start_matches(':').split(':') {
        let digits = word.len() - word.trim_end_matches(|c: char| c.is_ascii_digit()).len();
        let (name, suffix) = word.split_at(word.len() - digits);
        if !suffix.is_empty() && channel.is_none() && !name.starts_with('*') {
            channel = suffix.parse().ok();
        }
        parts.push(canonical(name));
    }
    Some(Parsed {
        header: parts.join(":"),
        channel,
        query,
        args: args.to_owned(),
    })
}

/// Splits a line into its `;`-separated commands.
pub fn split_commands(line: &str) -> impl Iterator<Item = &str> {
    line.split(';').map(str::trim).filter(|c| !c.is_empty())
}

/// Formats values as the server's ASCII list: `{v1,v2,…}`.
pub fn format_list(values: &[f32]) -> String {
    let mut s = String::with_capacity(values.len() * 9 + 2);
    s.push('{');
    for (i, v) in values.iter().enumerate() {
        if i > 0 {
            s.push(',');
        }
        s.push_str(&format!("{v:.6}"));
    }
    s.push('}');
    s
}

/// Why a reply or an argument could not be read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ScpiError {
    /// A list item is not a number.
    #[error("value {index} of the list is `{text}`, not a number")]
    ListItem {
        /// 1-based position.
        index: usize,
        /// What was there.
        text: String,
    },
    /// A binary block's payload is not whole samples.
    #[error("binary block of {0} bytes is not a whole number of 4-byte samples")]
    PartialSample(usize),
    /// A binary block does not start with `#`.
    #[error("expected a binary block starting with `#`, got {0:?}")]
    NotABlock(String),
    /// The length digit is not 1–9.
    #[error("binary block length digit is `{0}`")]
    LengthDigit(char),
    /// The length is not a number.
    #[error("binary block length is not a number")]
    Length,
}

/// Parses a comma-separated list of numbers, with or without braces.
pub fn parse_list(text: &str) -> Result<Vec<f32>, ScpiError> {
    let inner = text.trim().trim_start_matches('{').trim_end_matches('}');
    if inner.trim().is_empty() {
        return Ok(Vec::new());
    }
    inner
        .split(',')
        .enumerate()
        .map(|(i, v)| {
            v.trim().parse::<f32>().map_err(|_| ScpiError::ListItem {
                index: i + 1,
                text: v.trim().to_owned(),
            })
        })
        .collect()
}

/// Byte order of binary sample blocks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ByteOrder {
    /// Big-endian (the server's historical default).
    Big,
    /// Little-endian.
    Little,
}

/// Encodes f32 samples as a definite-length block `#<d><len><bytes>`.
pub fn encode_block(values: &[f32], order: ByteOrder) -> Vec<u8> {
    let mut payload = Vec::with_capacity(values.len() * 4);
    for v in values {
        payload.extend_from_slice(&match order {
            ByteOrder::Big => v.to_be_bytes(),
            ByteOrder::Little => v.to_le_bytes(),
        });
    }
    let len = payload.len().to_string();
    let mut out = format!("#{}{}", len.len(), len).into_bytes();
    out.extend_from_slice(&payload);
    out
}

/// Decodes the payload of a block into f32 samples.
pub fn decode_samples(payload: &[u8], order: ByteOrder) -> Result<Vec<f32>, ScpiError> {
    if !payload.len().is_multiple_of(4) {
        return Err(ScpiError::PartialSample(payload.len()));
    }
    Ok(payload
        .chunks_exact(4)
        .map(|c| {
            let b = [c[0], c[1], c[2], c[3]];
            match order {
                ByteOrder::Big => f32::from_be_bytes(b),
                ByteOrder::Little => f32::from_le_bytes(b),
            }
        })
        .collect())
}

/// Reads a definite-length block header (`#<d><len>`) from its first bytes; returns
/// (header length, payload length).
pub fn block_header(bytes: &[u8]) -> Result<Option<(usize, usize)>, ScpiError> {
    if bytes.is_empty() {
        return Ok(None);
    }
    if bytes[0] != b'#' {
        return Err(ScpiError::NotABlock(
            String::from_utf8_lossy(&bytes[..bytes.len().min(16)]).into_owned(),
        ));
    }
    let Some(&d) = bytes.get(1) else {
        return Ok(None);
    };
    let digits = (d as char)
        .to_digit(10)
        .filter(|d| *d > 0)
        .ok_or(ScpiError::LengthDigit(d as char))? as usize;
    if bytes.len() < 2 + digits {
        return Ok(None);
    }
    let len: usize = std::str::from_utf8(&bytes[2..2 + digits])
        .ok()
        .and_then(|s| s.parse().ok())
        .ok_or(ScpiError::Length)?;
    Ok(Some((2 + digits, len)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn short_and_long_forms_in_any_case_are_the_same_command() {
        let a = parse("SOUR1:TRAC:DATA:DATA 0.1,0.2").unwrap();
        let b = parse("source1:trace:data:data 0.1,0.2").unwrap();
        let c = parse(":Sour1:Trac:Data:Data 0.1,0.2").unwrap();
        assert_eq!(a, b);
        assert_eq!(a, c);
        assert_eq!(a.header, "SOUR:TRAC:DATA:DATA");
        assert_eq!(a.channel, Some(1));
        let q = parse("ACQuire:TRIGger:STATe?").unwrap();
        assert_eq!((q.header.as_str(), q.query), ("ACQ:TRIG:STAT", true));
        assert_eq!(
            parse("OUTPUT2:STATE ON").unwrap(),
            parse("outp2:stat ON").unwrap()
        );
        assert_eq!(parse("*IDN?").unwrap().header, "*IDN");
        assert_eq!(parse("ACQ:SOUR2:DATA?").unwrap().channel, Some(2));
    }

    #[test]
    fn lists_and_blocks_round_trip() {
        let v = [0.5f32, -0.25, 1.0];
        assert_eq!(parse_list(&format_list(&v)).unwrap(), v);
        assert!(
            parse_list("1,x,3")
                .unwrap_err()
                .to_string()
                .contains("value 2")
        );
        for order in [ByteOrder::Big, ByteOrder::Little] {
            let block = encode_block(&v, order);
            let (h, len) = block_header(&block).unwrap().unwrap();
            assert_eq!(len, 12);
            assert_eq!(decode_samples(&block[h..h + len], order).unwrap(), v);
        }
        assert!(block_header(b"TD").is_err());
        assert_eq!(block_header(b"#").unwrap(), None);
    }

    #[test]
    fn commands_split_on_semicolons() {
        let c: Vec<&str> = split_commands("ACQ:START; ACQ:TRIG AWG_PE;;SOUR:TRIG:INT").collect();
        assert_eq!(c, ["ACQ:START", "ACQ:TRIG AWG_PE", "SOUR:TRIG:INT"]);
    }
}
