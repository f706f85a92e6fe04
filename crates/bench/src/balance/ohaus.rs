//! OHAUS print lines: parser, formatter and the sans-IO line reader.
//!
//! An OHAUS balance (Explorer EX224 in the paper's setup) answers `IP` (immediate print)
//! or, after `CP`, prints continuously, one line per reading, e.g. (`_` = space)
//!
//! ```text
//! _____12.3456_g__      stable
//! ___12.3456_g_?        unstable (`?` is the stability mark)
//! ___-0.0012_g          negative
//! _____176.30_g_?_00:00:15   interval print with a time stamp
//! ES                    error reply (invalid command, or no stability within 40 s)
//! ```
//!
//! Fields are separated by blanks: the weight right-justified with its polarity (`-`
//! attached or in front, blanks if positive), the unit, `?` when unstable, optionally a
//! G/N/NET/T/TOTAL marker and an `hh:mm:ss` time stamp. Output ends in CR LF; the reader
//! accepts CR, LF, CR LF or LF CR.
//!
//! This file depends on `std` only, so the fuzz crate includes it by path
//! (`fuzz/fuzz_targets/ohaus_line.rs`). Nothing here panics on any input.

use std::fmt;

/// Longest line (without terminator) the parser accepts, bytes.
pub const MAX_LINE_LEN: usize = 96;
/// Most significant digits, and most decimals, in a weight (keeps the mantissa exact
/// in an `f64` and 10^decimals exact).
pub const MAX_DIGITS: usize = 15;

/// A mass unit an OHAUS balance prints.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum MassUnit {
    /// mg.
    Milligram,
    /// g.
    Gram,
    /// kg.
    Kilogram,
    /// ct (metric carat, 0.2 g).
    Carat,
    /// oz (avoirdupois ounce).
    Ounce,
    /// ozt (troy ounce).
    OunceTroy,
    /// lb (avoirdupois pound).
    Pound,
    /// dwt (pennyweight).
    Pennyweight,
    /// GN (grain).
    Grain,
}

impl MassUnit {
    /// Every unit.
    pub const ALL: [MassUnit; 9] = [
        MassUnit::Milligram,
        MassUnit::Gram,
        MassUnit::Kilogram,
        MassUnit::Carat,
        MassUnit::Ounce,
        MassUnit::OunceTroy,
        MassUnit::Pound,
        MassUnit::Pennyweight,
        MassUnit::Grain,
    ];

    /// Kilograms per unit (exact by definition: NIST SP 811 appendix B).
    pub fn kg_per_unit(self) -> f64 {
        match self {
            MassUnit::Milligram => 1e-6,
            MassUnit::Gram => 1e-3,
            MassUnit::Kilogram => 1.0,
            MassUnit::Carat => 2e-4,
            MassUnit::Ounce => 0.028_349_523_125,
            MassUnit::OunceTroy => 0.031_103_476_8,
            MassUnit::Pound => 0.453_592_37,
            MassUnit::Pennyweight => 0.001_555_173_84,
            MassUnit::Grain => 6.479_891e-5,
        }
    }

    /// The symbol OHAUS prints.
    pub fn symbol(self) -> &'static str {
        match self {
            MassUnit::Milligram => "mg",
            MassUnit::Gram => "g",
            MassUnit::Kilogram => "kg",
            MassUnit::Carat => "ct",
            MassUnit::Ounce => "oz",
            MassUnit::OunceTroy => "ozt",
            MassUnit::Pound => "lb",
            MassUnit::Pennyweight => "dwt",
            MassUnit::Grain => "GN",
        }
    }

    /// The unit for a printed symbol (ASCII case-insensitive: `Kg`, `KG` and `kg` alike).
    pub fn from_symbol(symbol: &[u8]) -> Option<Self> {
        MassUnit::ALL
            .into_iter()
            .find(|u| u.symbol().as_bytes().eq_ignore_ascii_case(symbol))
    }
}

/// The gross/net/total marker some print formats add.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum WeighMode {
    /// `G` (gross).
    Gross,
    /// `N` or `NET`.
    Net,
    /// `T` or `TOTAL` (accumulation).
    Total,
}

impl WeighMode {
    fn from_token(token: &[u8]) -> Option<Self> {
        const TABLE: [(&str, WeighMode); 6] = [
            ("G", WeighMode::Gross),
            ("GROSS", WeighMode::Gross),
            ("N", WeighMode::Net),
            ("NET", WeighMode::Net),
            ("T", WeighMode::Total),
            ("TOTAL", WeighMode::Total),
        ];
        TABLE
            .iter()
            .find(|(t, _)| t.as_bytes().eq_ignore_ascii_case(token))
            .map(|&(_, m)| m)
    }

    fn symbol(self) -> &'static str {
        match self {
            WeighMode::Gross => "G",
            WeighMode::Net => "N",
            WeighMode::Total => "TOTAL",
        }
    }
}

/// One reading, exactly as printed: value = `mantissa` · 10^−`decimals` `unit`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct OhausReading {
    /// The printed digits as an integer (sign included).
    pub mantissa: i64,
    /// Digits after the decimal point.
    pub decimals: u8,
    /// Unit printed.
    pub unit: MassUnit,
    /// False when the line carried the `?` mark.
    pub stable: bool,
    /// G/N/TOTAL marker, if printed.
    pub mode: Option<WeighMode>,
}

impl OhausReading {
    /// The value in the printed unit (the correctly rounded decimal).
    pub fn value_in_unit(&self) -> f64 {
        self.mantissa as f64 / pow10(self.decimals)
    }

    /// The mass in kilograms (SI inside).
    pub fn mass_kg(&self) -> f64 {
        self.value_in_unit() * self.unit.kg_per_unit()
    }

    /// The readability of the printed value (one last digit), kg.
    pub fn resolution_kg(&self) -> f64 {
        self.unit.kg_per_unit() / pow10(self.decimals)
    }
}

fn pow10(decimals: u8) -> f64 {
    // decimals ≤ MAX_DIGITS ≤ 22: 10^d is exact in f64.
    10f64.powi(i32::from(decimals))
}

/// A parsed line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum OhausLine {
    /// A weight reading.
    Reading(OhausReading),
    /// `ES`: the balance refused a command or timed out waiting for stability.
    ErrorReply,
}

/// Why a line is not an OHAUS print line. Every variant says where.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub enum OhausParseError {
    /// Only blanks.
    Empty,
    /// Longer than [`MAX_LINE_LEN`].
    TooLong {
        /// Length without the terminator, bytes.
        len: usize,
    },
    /// A byte that is not printable ASCII (or blank) at `position`.
    BadByte {
        /// The byte.
        byte: u8,
        /// Its offset in the line.
        position: usize,
    },
    /// The first field is not a number.
    BadNumber {
        /// Offset of the field.
        position: usize,
    },
    /// More than [`MAX_DIGITS`] significant digits, or decimals.
    TooManyDigits {
        /// Digits found (at least `MAX_DIGITS + 1`).
        digits: usize,
    },
    /// No unit after the number.
    MissingUnit,
    /// The unit field is not a known mass unit.
    UnknownUnit {
        /// Offset of the field.
        position: usize,
    },
    /// A field after the unit that is none of `?`, G/N/NET/T/TOTAL, hh:mm:ss.
    UnexpectedField {
        /// Offset of the field.
        position: usize,
    },
}

impl fmt::Display for OhausParseError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            OhausParseError::Empty => write!(f, "empty line"),
            OhausParseError::TooLong { len } => {
                write!(f, "line of {len} bytes is longer than {MAX_LINE_LEN}")
            }
            OhausParseError::BadByte { byte, position } => {
                write!(f, "byte {byte:#04x} at {position} is not printable ASCII")
            }
            OhausParseError::BadNumber { position } => {
                write!(f, "the weight field at {position} is not a number")
            }
            OhausParseError::TooManyDigits { digits } => {
                write!(
                    f,
                    "weight has {digits} digits or decimals, at most {MAX_DIGITS} are accepted"
                )
            }
            OhausParseError::MissingUnit => write!(f, "no unit after the weight"),
            OhausParseError::UnknownUnit { position } => {
                write!(f, "the unit field at {position} is not a known mass unit")
            }
            OhausParseError::UnexpectedField { position } => {
                write!(f, "unexpected field at {position}")
            }
        }
    }
}

impl std::error::Error for OhausParseError {}

/// Blank-separated fields with their offsets.
struct Fields<'a> {
    line: &'a [u8],
    at: usize,
}

impl<'a> Iterator for Fields<'a> {
    type Item = (usize, &'a [u8]);

    fn next(&mut self) -> Option<Self::Item> {
        let rest = self.line.get(self.at..)?;
        let start = self.at + rest.iter().position(|b| !is_blank(*b))?;
        let tail = self.line.get(start..)?;
        let len = tail.iter().position(|b| is_blank(*b)).unwrap_or(tail.len());
        self.at = start + len;
        Some((start, tail.get(..len)?))
    }
}

fn is_blank(b: u8) -> bool {
    b == b' ' || b == b'\t'
}

/// Parses a number field `[+-]digits[.digits]` (at least one digit) into
/// (mantissa without sign, decimals).
fn parse_number(field: &[u8], position: usize) -> Result<(i64, u8), OhausParseError> {
    let mut mantissa: i64 = 0;
    let mut digits = 0usize;
    let mut decimals: Option<u8> = None;
    let mut seen_digit = false;
    for &b in field {
        match b {
            b'0'..=b'9' => {
                seen_digit = true;
                // Leading zeros are not significant.
                if mantissa != 0 || b != b'0' {
                    digits += 1;
                }
                if let Some(d) = decimals.as_mut() {
                    *d += 1;
                }
                if digits > MAX_DIGITS || decimals.is_some_and(|d| usize::from(d) > MAX_DIGITS) {
                    return Err(OhausParseError::TooManyDigits {
                        digits: digits.max(MAX_DIGITS + 1),
                    });
                }
                // ≤ 15 significant digits: no overflow.
                mantissa = mantissa * 10 + i64::from(b - b'0');
            }
            b'.' if decimals.is_none() => decimals = Some(0),
            _ => return Err(OhausParseError::BadNumber { position }),
        }
    }
    if !seen_digit {
        return Err(OhausParseError::BadNumber { position });
    }
    Ok((mantissa, decimals.unwrap_or(0)))
}

fn is_time_stamp(field: &[u8]) -> bool {
    // hh:mm:ss (hours may have more digits).
    let parts = field.split(|&b| b == b':');
    let mut n = 0;
    for p in parts {
        n += 1;
        if p.is_empty() || p.len() > 4 || !p.iter().all(u8::is_ascii_digit) {
            return false;
        }
    }
    n == 3
}

/// Parses one line (with or without its CR/LF terminator; leading and trailing blanks
/// are ignored). Never panics.
pub fn parse_line(line: &[u8]) -> Result<OhausLine, OhausParseError> {
    let mut line = line;
    while let [rest @ .., b'\r' | b'\n' | b' ' | b'\t'] = line {
        line = rest;
    }
    if line.len() > MAX_LINE_LEN {
        return Err(OhausParseError::TooLong { len: line.len() });
    }
    if let Some(position) = line
        .iter()
        .position(|&b| !(b == b'\t' || (b' '..=b'~').contains(&b)))
    {
        return Err(OhausParseError::BadByte {
            byte: line[position],
            position,
        });
    }
    let mut fields = Fields { line, at: 0 }.peekable();
    let Some(&(first_at, first)) = fields.peek() else {
        return Err(OhausParseError::Empty);
    };
    if first.eq_ignore_ascii_case(b"ES") {
        fields.next();
        return match fields.next() {
            None => Ok(OhausLine::ErrorReply),
            Some((position, _)) => Err(OhausParseError::UnexpectedField { position }),
        };
    }
    fields.next();
    // Polarity: attached (`-1.2`) or a field of its own (`-   1.2`).
    let (negative, number_at, number) = match first {
        [b'-'] | [b'+'] => match fields.next() {
            Some((at, f)) => (first == b"-", at, f),
            None => return Err(OhausParseError::BadNumber { position: first_at }),
        },
        [b'-', rest @ ..] => (true, first_at + 1, rest),
        [b'+', rest @ ..] => (false, first_at + 1, rest),
        _ => (false, first_at, first),
    };
    let (magnitude, decimals) = parse_number(number, number_at)?;
    let mantissa = if negative { -magnitude } else { magnitude };
    let Some((unit_at, unit_field)) = fields.next() else {
        return Err(OhausParseError::MissingUnit);
    };
    let mut stable = true;
    // Tolerate the mark glued to the unit (`g?`).
    let unit_field = match unit_field {
        [u @ .., b'?'] if !u.is_empty() => {
            stable = false;
            u
        }
        u => u,
    };
    let unit = MassUnit::from_symbol(unit_field)
        .ok_or(OhausParseError::UnknownUnit { position: unit_at })?;
    let mut mode = None;
    let mut time_seen = false;
    for (position, field) in fields {
        if field == b"?" && stable {
            stable = false;
        } else if let Some(m) = WeighMode::from_token(field).filter(|_| mode.is_none()) {
            mode = Some(m);
        } else if !time_seen && is_time_stamp(field) {
            time_seen = true;
        } else {
            return Err(OhausParseError::UnexpectedField { position });
        }
    }
    Ok(OhausLine::Reading(OhausReading {
        mantissa,
        decimals,
        unit,
        stable,
        mode,
    }))
}

/// Formats a reading as a balance prints it: the value right-justified in 11 columns, a
/// blank, the unit, then ` ?` if unstable, the mode marker if any, and CR LF.
/// [`parse_line`] of the result gives the reading back.
pub fn format_reading(reading: &OhausReading) -> String {
    let mut value = String::with_capacity(24);
    let magnitude = reading.mantissa.unsigned_abs();
    if reading.mantissa < 0 {
        value.push('-');
    }
    let d = usize::from(reading.decimals);
    let digits = magnitude.to_string();
    if d == 0 {
        value.push_str(&digits);
    } else {
        let padded = format!("{digits:0>width$}", width = d + 1);
        let (int, frac) = padded.split_at(padded.len() - d);
        value.push_str(int);
        value.push('.');
        value.push_str(frac);
    }
    let mut line = format!("{value:>11} {}", reading.unit.symbol());
    if !reading.stable {
        line.push_str(" ?");
    }
    if let Some(m) = reading.mode {
        line.push(' ');
        line.push_str(m.symbol());
    }
    line.push_str("\r\n");
    line
}

/// Counters of a [`BalanceReader`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash)]
pub struct BalanceCounters {
    /// Non-blank lines received (readings + error replies + malformed).
    pub lines: u64,
    /// Readings parsed.
    pub readings: u64,
    /// Readings carrying the unstable mark.
    pub unstable: u64,
    /// `ES` replies.
    pub error_replies: u64,
    /// Lines that did not parse (counted and skipped).
    pub malformed: u64,
}

/// Sans-IO line accumulator: bytes in, parsed lines out. Lines end at CR or LF (so CR LF,
/// LF CR, CR and LF all work; the blank "line" between the two is skipped). A line longer
/// than [`MAX_LINE_LEN`] is counted as malformed and skipped up to its end, without
/// buffering it.
#[derive(Debug, Clone, Default)]
pub struct BalanceReader {
    buf: Vec<u8>,
    /// The latest line returned, as received (terminator stripped).
    last_line: Vec<u8>,
    overlong: bool,
    counters: BalanceCounters,
    last_error: Option<OhausParseError>,
}

impl BalanceReader {
    /// An empty reader.
    pub fn new() -> Self {
        BalanceReader {
            buf: Vec::with_capacity(MAX_LINE_LEN + 1),
            ..Default::default()
        }
    }

    /// Feeds bytes; the iterator yields every complete line's reading or `ES` reply
    /// (malformed lines are counted and skipped). Bytes of an unfinished line are kept
    /// for the next call; drop the iterator early and the unread bytes are lost.
    pub fn feed<'r, 'b>(&'r mut self, bytes: &'b [u8]) -> Feed<'r, 'b> {
        Feed {
            reader: self,
            rest: bytes,
        }
    }

    /// Counters so far.
    pub fn counters(&self) -> BalanceCounters {
        self.counters
    }

    /// Why the latest malformed line was refused.
    pub fn last_error(&self) -> Option<OhausParseError> {
        self.last_error
    }

    /// The latest line parsed (a reading, `ES`, or a malformed one), as the balance sent
    /// it without its terminator; bytes that are not UTF-8 are replaced.
    pub fn last_line(&self) -> String {
        String::from_utf8_lossy(&self.last_line).into_owned()
    }

    /// Bytes of the current unfinished line.
    pub fn pending_len(&self) -> usize {
        self.buf.len()
    }

    fn finish_line(&mut self) -> Option<OhausLine> {
        if self.overlong {
            self.overlong = false;
            self.buf.clear();
            self.counters.lines += 1;
            self.counters.malformed += 1;
            self.last_error = Some(OhausParseError::TooLong {
                len: MAX_LINE_LEN + 1,
            });
            return None;
        }
        if self.buf.iter().all(|&b| is_blank(b)) {
            self.buf.clear();
            return None;
        }
        self.counters.lines += 1;
        let parsed = parse_line(&self.buf);
        std::mem::swap(&mut self.last_line, &mut self.buf);
        self.buf.clear();
        match parsed {
            Ok(line) => {
                match line {
                    OhausLine::Reading(r) => {
                        self.counters.readings += 1;
                        if !r.stable {
                            self.counters.unstable += 1;
                        }
                    }
                    OhausLine::ErrorReply => self.counters.error_replies += 1,
                }
                Some(line)
            }
            Err(e) => {
                self.counters.malformed += 1;
                self.last_error = Some(e);
                None
            }
        }
    }
}

/// Iterator returned by [`BalanceReader::feed`].
#[derive(Debug)]
pub struct Feed<'r, 'b> {
    reader: &'r mut BalanceReader,
    rest: &'b [u8],
}

impl Feed<'_, '_> {
    /// The next line with its text as received (terminator stripped).
    pub fn next_with_raw(&mut self) -> Option<(OhausLine, String)> {
        let line = self.next()?;
        Some((line, self.reader.last_line()))
    }
}

impl Iterator for Feed<'_, '_> {
    type Item = OhausLine;

    fn next(&mut self) -> Option<OhausLine> {
        loop {
            let end = self.rest.iter().position(|&b| b == b'\r' || b == b'\n');
            let Some(end) = end else {
                let r = &mut *self.reader;
                if !r.overlong {
                    if r.buf.len() + self.rest.len() > MAX_LINE_LEN {
                        r.overlong = true;
                        r.buf.clear();
                    } else {
                        r.buf.extend_from_slice(self.rest);
                    }
                }
                self.rest = &[];
                return None;
            };
            let (piece, tail) = self.rest.split_at(end);
            self.rest = tail.get(1..).unwrap_or(&[]);
            let r = &mut *self.reader;
            if !r.overlong {
                if r.buf.len() + piece.len() > MAX_LINE_LEN {
                    r.overlong = true;
                    r.buf.clear();
                } else {
                    r.buf.extend_from_slice(piece);
                }
            }
            if let Some(line) = r.finish_line() {
                return Some(line);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn reading(line: &str) -> OhausReading {
        match parse_line(line.as_bytes()) {
            Ok(OhausLine::Reading(r)) => r,
            other => panic!("{line:?} → {other:?}"),
        }
    }

    #[test]
    fn typical_lines() {
        let r = reading("     12.3456 g  ");
        assert_eq!(
            (r.mantissa, r.decimals, r.unit, r.stable),
            (123456, 4, MassUnit::Gram, true)
        );
        assert!((r.mass_kg() - 0.0123456).abs() < 1e-18);
        let r = reading("   12.3456 g ?\r\n");
        assert!(!r.stable);
        let r = reading("-0.0012 g");
        assert_eq!(r.mantissa, -12);
        assert_eq!(r.value_in_unit(), -0.0012);
        let r = reading("-    5.1 mg\n");
        assert_eq!((r.mantissa, r.unit), (-51, MassUnit::Milligram));
        assert_eq!(reading("1.000 Kg").unit, MassUnit::Kilogram);
        let r = reading("*****176.30 g ? 00:00:15".replace('*', " ").as_str());
        assert!(!r.stable);
        assert_eq!(reading("  207.80 g TOTAL").mode, Some(WeighMode::Total));
        assert_eq!(reading("  1.5 g? N").mode, Some(WeighMode::Net));
        assert_eq!(parse_line(b"ES\r\n"), Ok(OhausLine::ErrorReply));
        assert_eq!(parse_line(b"  ES "), Ok(OhausLine::ErrorReply));
    }

    #[test]
    fn malformed_lines() {
        assert_eq!(parse_line(b"   \r\n"), Err(OhausParseError::Empty));
        assert_eq!(parse_line(b"12.3"), Err(OhausParseError::MissingUnit));
        assert_eq!(
            parse_line(b"12.3 lbs"),
            Err(OhausParseError::UnknownUnit { position: 5 })
        );
        assert_eq!(
            parse_line(b"1.2.3 g"),
            Err(OhausParseError::BadNumber { position: 0 })
        );
        assert_eq!(
            parse_line(b"- g"),
            Err(OhausParseError::BadNumber { position: 2 })
        );
        assert_eq!(
            parse_line(b"."),
            Err(OhausParseError::BadNumber { position: 0 })
        );
        assert_eq!(
            parse_line(b"1 g ? ?"),
            Err(OhausParseError::UnexpectedField { position: 6 })
        );
        assert_eq!(
            parse_line(b"1 g\x00"),
            Err(OhausParseError::BadByte {
                byte: 0,
                position: 3
            })
        );
        assert_eq!(
            parse_line(b"1234567890123456 g"),
            Err(OhausParseError::TooManyDigits { digits: 16 })
        );
        assert_eq!(
            parse_line(b"ES 1"),
            Err(OhausParseError::UnexpectedField { position: 3 })
        );
    }

    #[test]
    fn format_round_trips() {
        for (m, d) in [
            (0, 0),
            (5, 4),
            (-5, 4),
            (123456, 4),
            (-12, 4),
            (1, 1),
            (999_999_999_999_999, 15),
        ] {
            for stable in [true, false] {
                let r = OhausReading {
                    mantissa: m,
                    decimals: d,
                    unit: MassUnit::Gram,
                    stable,
                    mode: None,
                };
                let s = format_reading(&r);
                assert_eq!(reading(&s), r, "{s:?}");
            }
        }
        let r = OhausReading {
            mantissa: -5,
            decimals: 4,
            unit: MassUnit::Gram,
            stable: true,
            mode: None,
        };
        assert_eq!(format_reading(&r), "    -0.0005 g\r\n");
    }

    #[test]
    fn reader_splits_counts_and_skips() {
        let mut rd = BalanceReader::new();
        let input = b"  1.0000 g\r\n  2.0000 g ?\n\rgarbage\r\nES\r\n  3.00";
        let mut got: Vec<OhausLine> = Vec::new();
        for chunk in input.chunks(3) {
            got.extend(rd.feed(chunk));
        }
        assert_eq!(got.len(), 3);
        assert_eq!(got[2], OhausLine::ErrorReply);
        let c = rd.counters();
        assert_eq!(
            (
                c.lines,
                c.readings,
                c.unstable,
                c.malformed,
                c.error_replies
            ),
            (4, 2, 1, 1, 1)
        );
        assert_eq!(rd.pending_len(), 6);
        let got: Vec<_> = rd.feed(b"00 g\r").collect();
        assert_eq!(got.len(), 1);
        // An overlong line is skipped as a whole.
        let long = vec![b'1'; MAX_LINE_LEN * 3];
        assert_eq!(rd.feed(&long).count(), 0);
        assert_eq!(rd.feed(b" g\r\n 4 g\r\n").count(), 1);
        assert_eq!(rd.counters().malformed, 2);
        assert_eq!(
            rd.last_error(),
            Some(OhausParseError::TooLong {
                len: MAX_LINE_LEN + 1
            })
        );
    }
}
