//! Reading a possibly damaged recording: every intact chunk is used, whatever fails to
//! decompress or parse is skipped, and what was lost is reported.
//!
//! ```text
//!  file bytes ──▶ footer + summary intact? ── yes ──▶ chunk indexes: where every chunk starts
//!      │                                                 (a chunk whose length field is damaged
//!      ▼                                                  is still found)
//!  linear walk over the records ──▶ chunk: decompressed (bounded), CRC-checked, its records
//!      │ a record that does not parse                     parsed by hand (no length read from
//!      ▼                                                  the file allocates before it is checked)
//!  resynchronise: the next known chunk offset, or a byte scan for the next record that
//!  validates (a chunk whose CRC matches and decompresses, a metadata record that parses)
//! ```
//!
//! Nothing here trusts a length or a count from the file: every one is checked against
//! the bytes that are there and against [`ReadLimits`] before it is used. The lost time
//! ranges are given as MCAP log times (the caller maps them to run time).

use std::{
    collections::{BTreeMap, HashMap, VecDeque},
    fs::File,
    io::{self, Read, Seek, SeekFrom},
    path::Path,
};

use mcap::{
    records::op,
    sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions},
};

use crate::{
    error::ReadError,
    reader::{ChannelInfo, RecordedMessage},
};
use pumpbench_host_core::Nanos;

/// The MCAP magic at both ends of a file.
const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";
/// Opcode (1) + record length (8).
const RECORD_HEADER: usize = 9;
/// Footer record: opcode, length, summary_start, summary_offset_start, summary_crc.
const FOOTER_RECORD: usize = RECORD_HEADER + 20;

/// The memory (and work) budget of one read. Every size read from a file is checked
/// against it before it is used; exceeding a total is an error naming the limit.
///
/// The walk reads the file through a window of a few records (never the whole file), so
/// memory is bounded by [`Self::max_record_bytes`] (one chunk, compressed and decompressed)
/// and, for the time-ordered stream, [`Self::max_reorder_bytes`]: the default totals are
/// unbounded, so that a recording is limited by the disk alone. A caller that wants a
/// smaller budget (a fuzzer, a service) sets the totals.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ReadLimits {
    /// Largest file read, bytes (default: any).
    pub max_file_bytes: u64,
    /// Largest record: a chunk, compressed or decompressed, or any record in it, bytes.
    pub max_record_bytes: usize,
    /// Sum of the decompressed sizes of every chunk tried (including those tried while
    /// resynchronising), bytes.
    pub max_decompressed_bytes: u64,
    /// Sum of the payloads of the messages kept, bytes.
    pub max_message_bytes: u64,
    /// Messages kept.
    pub max_messages: u64,
    /// Payload bytes the time-ordered stream holds back to put one file's messages in
    /// log-time order (see [`crate::stream`]); beyond it messages go out in file order.
    pub max_reorder_bytes: u64,
}

/// The default budget: any file size and any number of messages (the walk holds one chunk
/// at a time), records (chunks) up to 256 MiB, 256 MiB held back for time order.
pub const DEFAULT_READ_LIMITS: ReadLimits = ReadLimits {
    max_file_bytes: u64::MAX,
    max_record_bytes: crate::reader::STREAM_RECORD_LIMIT_BYTES,
    max_decompressed_bytes: u64::MAX,
    max_message_bytes: u64::MAX,
    max_messages: u64::MAX,
    max_reorder_bytes: 256 << 20,
};

impl Default for ReadLimits {
    fn default() -> Self {
        DEFAULT_READ_LIMITS
    }
}

/// A span of the file that could not be used.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LostRange {
    /// Log time from which data is missing: the lost chunks' first message time from the
    /// chunk index, else the last message read before the damage; `None`: from the start.
    pub from: Option<Nanos>,
    /// Log time up to which data is missing (the first message read after it); `None`:
    /// to the end of the file.
    pub to: Option<Nanos>,
    /// Chunks skipped in it.
    pub chunks: u64,
    /// Messages skipped in it, as counted by the file's message indexes where they survive.
    pub messages: u64,
    /// Bytes of the file skipped.
    pub bytes: u64,
}

/// What a read found wrong with the file.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Damage {
    /// The summary section's chunk indexes were used.
    pub used_index: bool,
    /// The file has its footer and end magic (it was finished).
    pub finished: bool,
    /// Chunks skipped (failed to decompress, CRC mismatch, records that do not parse).
    pub chunks_skipped: u64,
    /// Messages skipped: those of skipped chunks (from message indexes), and messages on
    /// a channel the file never defines.
    pub messages_skipped: u64,
    /// Bytes of the file skipped.
    pub bytes_skipped: u64,
    /// The time ranges lost, in file order.
    pub lost: Vec<LostRange>,
    /// Where the file stops early (bytes read and why), for an unfinished file.
    pub truncated: Option<String>,
    /// The first few problems met, for the warning.
    pub problems: Vec<String>,
}

impl Damage {
    /// True when nothing was skipped and the file was finished.
    pub fn is_intact(&self) -> bool {
        self.finished
            && self.chunks_skipped == 0
            && self.messages_skipped == 0
            && self.bytes_skipped == 0
            && self.lost.is_empty()
            && self.truncated.is_none()
    }

    /// True when data was skipped before the file's end (not merely an unfinished tail):
    /// a lost range that something was read after, any lost range of a finished file, or
    /// skipped messages. The half-written last record of an unfinished file is its tail.
    pub fn has_losses(&self) -> bool {
        let unfinished_tail = |l: &LostRange| l.to.is_none() && self.truncated.is_some();
        self.lost.iter().any(|l| !unfinished_tail(l)) || self.messages_skipped > 0
    }

    fn problem(&mut self, p: String) {
        self.note(p);
    }

    /// Adds a problem (the first eight are kept).
    pub fn note(&mut self, p: String) {
        if self.problems.len() < 8 {
            self.problems.push(p);
        }
    }
}

/// Everything a salvaging read found.
#[derive(Debug, Clone)]
pub struct Salvaged {
    /// Messages in file order.
    pub messages: Vec<RecordedMessage>,
    /// Metadata records by name (a later record replaces an earlier one).
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    /// Channels, sorted by topic.
    pub channels: Vec<ChannelInfo>,
    /// What was wrong.
    pub damage: Damage,
}

/// A read that cannot go on: a total of the budget is exceeded.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{what} exceeds the limit of {limit} (the read's memory budget)")]
pub struct LimitError {
    /// What was counted.
    pub what: &'static str,
    /// The limit.
    pub limit: u64,
}

/// Reads `path`, salvaging what is intact (see the module docs).
pub fn salvage_file(path: impl AsRef<Path>, limits: &ReadLimits) -> Result<Salvaged, ReadError> {
    let path = path.as_ref();
    let source = FileSource::open(path, limits)?;
    salvage_source(Box::new(source), limits).map_err(|source| ReadError::Limit {
        path: path.to_path_buf(),
        source,
    })
}

/// Reads a file whole, refusing one larger than `limits.max_file_bytes`.
pub fn read_bounded(path: &Path, limits: &ReadLimits) -> Result<Vec<u8>, ReadError> {
    let io = |source| ReadError::Io {
        path: path.to_path_buf(),
        source,
    };
    let len = std::fs::metadata(path).map_err(io)?.len();
    if len > limits.max_file_bytes {
        return Err(ReadError::Limit {
            path: path.to_path_buf(),
            source: LimitError {
                what: "the file's size",
                limit: limits.max_file_bytes,
            },
        });
    }
    std::fs::read(path).map_err(io)
}

/// Salvages a recording held in memory.
pub fn salvage_bytes(bytes: &[u8], limits: &ReadLimits) -> Result<Salvaged, LimitError> {
    salvage_source(Box::new(bytes), limits)
}

fn salvage_source(
    source: Box<dyn ReadAt + '_>,
    limits: &ReadLimits,
) -> Result<Salvaged, LimitError> {
    let mut walker = Walker::from_source(source, *limits);
    let mut raw = Vec::new();
    let mut metadata = BTreeMap::new();
    while let Some(item) = walker.next_item()? {
        match item {
            Item::Metadata(name, map) => {
                metadata.insert(name, map);
            }
            Item::Message(m) => raw.push(m),
        }
    }
    let mut messages = Vec::with_capacity(raw.len());
    let mut unknown = 0;
    for m in raw {
        match walker.resolve(m) {
            Some(m) => messages.push(m),
            None => unknown += 1,
        }
    }
    let channels = walker.channels();
    let mut damage = walker.finish();
    if unknown > 0 {
        damage.messages_skipped += unknown;
        damage.problem(format!(
            "{unknown} messages on a channel the file does not define"
        ));
    }
    Ok(Salvaged {
        messages,
        metadata,
        channels,
        damage,
    })
}

/// Random access to a recording's bytes (a file, or bytes in memory).
pub trait ReadAt {
    /// The length, bytes.
    fn size_bytes(&self) -> u64;
    /// Fills `buf` with the bytes from `pos` on.
    fn read_exact_at(&mut self, pos: u64, buf: &mut [u8]) -> io::Result<()>;
}

impl ReadAt for &[u8] {
    fn size_bytes(&self) -> u64 {
        <[u8]>::len(self) as u64
    }
    fn read_exact_at(&mut self, pos: u64, buf: &mut [u8]) -> io::Result<()> {
        let at = usize::try_from(pos).map_err(io::Error::other)?;
        let src = self
            .get(at..at.saturating_add(buf.len()))
            .ok_or_else(|| io::Error::from(io::ErrorKind::UnexpectedEof))?;
        buf.copy_from_slice(src);
        Ok(())
    }
}

impl ReadAt for Vec<u8> {
    fn size_bytes(&self) -> u64 {
        <[u8]>::len(self) as u64
    }
    fn read_exact_at(&mut self, pos: u64, buf: &mut [u8]) -> io::Result<()> {
        self.as_slice().read_exact_at(pos, buf)
    }
}

/// A recording file, read where the walk needs it (its length taken at open).
pub struct FileSource {
    file: File,
    len: u64,
}

impl FileSource {
    /// Opens `path`, refusing a file larger than `limits.max_file_bytes`.
    pub fn open(path: &Path, limits: &ReadLimits) -> Result<FileSource, ReadError> {
        let io = |source| ReadError::Io {
            path: path.to_path_buf(),
            source,
        };
        let file = File::open(path).map_err(io)?;
        let meta = file.metadata().map_err(io)?;
        if meta.is_dir() {
            return Err(io(io::Error::other("is a directory")));
        }
        let len = meta.len();
        if len > limits.max_file_bytes {
            return Err(ReadError::Limit {
                path: path.to_path_buf(),
                source: LimitError {
                    what: "the file's size",
                    limit: limits.max_file_bytes,
                },
            });
        }
        Ok(FileSource { file, len })
    }
}

impl ReadAt for FileSource {
    fn size_bytes(&self) -> u64 {
        self.len
    }
    fn read_exact_at(&mut self, pos: u64, buf: &mut [u8]) -> io::Result<()> {
        self.file.seek(SeekFrom::Start(pos))?;
        self.file.read_exact(buf)
    }
}

/// Bytes read from the source at a time (a record larger than this is read whole).
const WINDOW_BYTES: usize = 1 << 20;

/// The part of the source the walk is looking at: at most one window or one record.
struct Window<'a> {
    src: Box<dyn ReadAt + 'a>,
    len: usize,
    buf: Vec<u8>,
    start: usize,
    /// A read failed: the walk sees the file end there.
    failed: Option<String>,
}

impl<'a> Window<'a> {
    fn new(src: Box<dyn ReadAt + 'a>) -> Self {
        let len = usize::try_from(src.size_bytes()).unwrap_or(usize::MAX);
        Window {
            src,
            len,
            buf: Vec::new(),
            start: 0,
            failed: None,
        }
    }

    /// The `n` bytes at `pos`, `None` past the end (or after a failed read).
    fn get(&mut self, pos: usize, n: usize) -> Option<&[u8]> {
        let end = pos.checked_add(n)?;
        if end > self.len {
            return None;
        }
        let have = self.start..self.start + self.buf.len();
        if pos >= have.start && end <= have.end {
            return Some(&self.buf[pos - self.start..end - self.start]);
        }
        if self.failed.is_some() {
            return None;
        }
        let want = n.max(WINDOW_BYTES).min(self.len - pos);
        if self.buf.capacity() > want.saturating_mul(2) {
            // A large record is done with: give its memory back.
            self.buf = Vec::new();
        }
        self.buf.clear();
        self.buf.resize(want, 0);
        if let Err(e) = self.src.read_exact_at(pos as u64, &mut self.buf) {
            self.failed = Some(format!("reading at byte {pos} failed: {e}"));
            self.buf.clear();
            return None;
        }
        self.start = pos;
        Some(&self.buf[..n])
    }
}

/// A message as found, before its channel is resolved.
#[derive(Debug, Clone)]
pub struct RawMessage {
    /// The channel id.
    pub channel_id: u16,
    /// Sequence number.
    pub sequence: u32,
    /// Log time, ns.
    pub log_time: u64,
    /// Publish time, ns.
    pub publish_time: u64,
    /// Payload.
    pub data: Vec<u8>,
}

/// What the walk yields, in file order.
#[derive(Debug, Clone)]
pub enum Item {
    /// A metadata record.
    Metadata(String, BTreeMap<String, String>),
    /// A message (resolve it with [`Walker::resolve`]).
    Message(RawMessage),
}

/// A chunk as the summary's chunk index describes it.
#[derive(Debug, Clone, Copy)]
struct IndexedChunk {
    length: u64,
    start: u64,
    end: u64,
}

/// The walk over a file's records (see the module docs); yields items lazily, one chunk
/// decompressed at a time.
pub struct Walker<'a> {
    src: Window<'a>,
    limits: ReadLimits,
    pos: usize,
    /// Where the data section ends when the summary is known (the walk stops there).
    data_end: Option<usize>,
    known: BTreeMap<usize, IndexedChunk>,
    pending: VecDeque<Item>,
    /// A chunk decoded while resynchronising: (offset, its items).
    prefetched: Option<(usize, Vec<Item>)>,
    schemas: HashMap<u16, (String, String, Vec<u8>)>,
    channels: HashMap<u16, (String, String, u16)>,
    decompressed: u64,
    message_bytes: u64,
    messages: u64,
    resync_work: u64,
    damage: Damage,
    open_loss: Option<OpenLoss>,
    last_good: Option<u64>,
    /// Message indexes that follow a skipped chunk count its messages.
    after_lost_chunk: bool,
    done: bool,
    summary_metadata: Vec<String>,
    /// (chunk offset, earliest start of it and the chunks after it), by offset.
    horizons: Vec<(usize, u64)>,
    /// Earliest log time of the last chunk committed.
    last_chunk_start: Option<u64>,
}

#[derive(Debug, Clone, Copy)]
struct OpenLoss {
    range: LostRange,
    /// Every lost piece was a chunk the index knows: its times are exact.
    exact: Option<(u64, u64)>,
    all_indexed: bool,
}

/// A little-endian cursor that checks every length against what is there.
struct Cur<'a> {
    b: &'a [u8],
}

impl<'a> Cur<'a> {
    fn take(&mut self, n: usize) -> Option<&'a [u8]> {
        if n > self.b.len() {
            return None;
        }
        let (a, rest) = self.b.split_at(n);
        self.b = rest;
        Some(a)
    }
    fn u16(&mut self) -> Option<u16> {
        Some(u16::from_le_bytes(self.take(2)?.try_into().ok()?))
    }
    fn u32(&mut self) -> Option<u32> {
        Some(u32::from_le_bytes(self.take(4)?.try_into().ok()?))
    }
    fn u64(&mut self) -> Option<u64> {
        Some(u64::from_le_bytes(self.take(8)?.try_into().ok()?))
    }
    fn string(&mut self) -> Option<String> {
        let n = usize::try_from(self.u32()?).ok()?;
        String::from_utf8(self.take(n)?.to_vec()).ok()
    }
    fn bytes32(&mut self) -> Option<&'a [u8]> {
        let n = usize::try_from(self.u32()?).ok()?;
        self.take(n)
    }
    fn string_map(&mut self) -> Option<BTreeMap<String, String>> {
        let mut inner = Cur { b: self.bytes32()? };
        let mut out = BTreeMap::new();
        while !inner.b.is_empty() {
            let k = inner.string()?;
            let v = inner.string()?;
            if out.insert(k, v).is_some() {
                return None;
            }
        }
        Some(out)
    }
}

fn record_at(w: &mut Window<'_>, pos: usize, end: usize) -> Option<(u8, usize)> {
    if pos.checked_add(RECORD_HEADER)? > end {
        return None;
    }
    let h = w.get(pos, RECORD_HEADER)?;
    let opcode = h[0];
    let len = u64::from_le_bytes(h[1..9].try_into().ok()?);
    let avail = end.checked_sub(pos + RECORD_HEADER)?;
    let len = usize::try_from(len).ok().filter(|l| *l <= avail)?;
    (0x01..=0x0F).contains(&opcode).then_some((opcode, len))
}

enum Inner {
    Schema(u16, String, String, Vec<u8>),
    Channel(u16, String, String, u16),
    Message(RawMessage),
    Other,
}

fn parse_schema(data: &[u8]) -> Option<Inner> {
    let mut c = Cur { b: data };
    let id = c.u16()?;
    let name = c.string()?;
    let encoding = c.string()?;
    let body = c.bytes32()?;
    Some(Inner::Schema(id, name, encoding, body.to_vec()))
}

fn parse_channel(data: &[u8]) -> Option<Inner> {
    let mut c = Cur { b: data };
    let id = c.u16()?;
    let schema_id = c.u16()?;
    let topic = c.string()?;
    let encoding = c.string()?;
    let _meta = c.string_map()?;
    Some(Inner::Channel(id, topic, encoding, schema_id))
}

fn parse_message(data: &[u8]) -> Option<Inner> {
    let mut c = Cur { b: data };
    Some(Inner::Message(RawMessage {
        channel_id: c.u16()?,
        sequence: c.u32()?,
        log_time: c.u64()?,
        publish_time: c.u64()?,
        data: c.b.to_vec(),
    }))
}

fn parse_metadata(data: &[u8]) -> Option<(String, BTreeMap<String, String>)> {
    let mut c = Cur { b: data };
    let name = c.string()?;
    let map = c.string_map()?;
    c.b.is_empty().then_some((name, map))
}

/// Messages listed by a message index record.
fn message_index_entries(data: &[u8]) -> Option<u64> {
    let mut c = Cur { b: data };
    let _channel = c.u16()?;
    let n = c.u32()?;
    (n % 16 == 0 && c.b.len() == n as usize).then_some(u64::from(n / 16))
}

fn parse_chunk_index(data: &[u8]) -> Option<(usize, IndexedChunk)> {
    let mut c = Cur { b: data };
    let start = c.u64()?;
    let end = c.u64()?;
    let offset = usize::try_from(c.u64()?).ok()?;
    let length = c.u64()?;
    Some((offset, IndexedChunk { length, start, end }))
}

/// The summary's chunk indexes and channels, when the footer and summary are intact.
struct SummaryInfo {
    data_end: usize,
    chunks: BTreeMap<usize, IndexedChunk>,
    inner: Vec<Inner>,
    /// The names of the summary's metadata indexes.
    metadata_names: Vec<String>,
}

fn read_summary(w: &mut Window<'_>, max_record_bytes: usize) -> Option<SummaryInfo> {
    let len = w.len;
    if len < MAGIC.len() * 2 + FOOTER_RECORD || w.get(len - MAGIC.len(), MAGIC.len())? != MAGIC {
        return None;
    }
    let footer_pos = len - MAGIC.len() - FOOTER_RECORD;
    let (opcode, flen) = record_at(w, footer_pos, len - MAGIC.len())?;
    if opcode != op::FOOTER || flen != 20 {
        return None;
    }
    let mut c = Cur {
        b: w.get(footer_pos + RECORD_HEADER, 20)?,
    };
    let summary_start = usize::try_from(c.u64()?).ok()?;
    if summary_start < MAGIC.len() || summary_start > footer_pos {
        return None;
    }
    let mut out = SummaryInfo {
        data_end: summary_start,
        chunks: BTreeMap::new(),
        inner: Vec::new(),
        metadata_names: Vec::new(),
    };
    let mut pos = summary_start;
    while pos < footer_pos {
        let (opcode, rlen) = record_at(w, pos, footer_pos)?;
        if rlen > max_record_bytes {
            return None;
        }
        let data = w.get(pos + RECORD_HEADER, rlen)?;
        match opcode {
            op::SCHEMA => out.inner.push(parse_schema(data)?),
            op::CHANNEL => out.inner.push(parse_channel(data)?),
            op::CHUNK_INDEX => {
                let (offset, chunk) = parse_chunk_index(data)?;
                out.chunks.insert(offset, chunk);
            }
            op::METADATA_INDEX => {
                let mut c = Cur { b: data };
                let (_, _, name) = (c.u64()?, c.u64()?, c.string()?);
                out.metadata_names.push(name);
            }
            _ => {}
        }
        pos += RECORD_HEADER + rlen;
    }
    Some(out)
}

impl<'a> Walker<'a> {
    /// A walk over `bytes`.
    pub fn new(bytes: &'a [u8], limits: ReadLimits) -> Self {
        Walker::from_source(Box::new(bytes), limits)
    }

    /// A walk over a file.
    pub fn open(path: &Path, limits: ReadLimits) -> Result<Walker<'static>, ReadError> {
        Ok(Walker::from_source(
            Box::new(FileSource::open(path, &limits)?),
            limits,
        ))
    }

    /// A walk over any source.
    pub fn from_source(source: Box<dyn ReadAt + 'a>, limits: ReadLimits) -> Self {
        let mut w = Walker {
            src: Window::new(source),
            limits,
            pos: MAGIC.len(),
            data_end: None,
            known: BTreeMap::new(),
            pending: VecDeque::new(),
            prefetched: None,
            schemas: HashMap::new(),
            channels: HashMap::new(),
            decompressed: 0,
            message_bytes: 0,
            messages: 0,
            resync_work: 0,
            damage: Damage::default(),
            open_loss: None,
            last_good: None,
            after_lost_chunk: false,
            done: false,
            summary_metadata: Vec::new(),
            horizons: Vec::new(),
            last_chunk_start: None,
        };
        if let Some(s) = read_summary(&mut w.src, limits.max_record_bytes) {
            w.damage.used_index = true;
            w.data_end = Some(s.data_end);
            w.known = s.chunks;
            w.summary_metadata = s.metadata_names;
            for i in s.inner {
                w.define(i);
            }
            // From each indexed chunk on, the earliest start of it and every later chunk.
            let mut min = u64::MAX;
            let mut h: Vec<(usize, u64)> = w
                .known
                .iter()
                .rev()
                .map(|(&offset, c)| {
                    min = min.min(c.start);
                    (offset, min)
                })
                .collect();
            h.reverse();
            w.horizons = h;
        }
        if w.src.get(0, MAGIC.len()) != Some(MAGIC.as_slice()) {
            w.damage
                .problem("the file does not start with the MCAP magic".into());
            w.resync_from(0);
            let q = w.pos;
            if q > 0 {
                w.lose(q as u64, false, None);
            }
        }
        w
    }

    fn end(&self) -> usize {
        self.data_end.unwrap_or(self.src.len)
    }

    /// The names of the metadata records the summary lists (empty without a summary).
    pub fn summary_metadata_names(&self) -> &[String] {
        &self.summary_metadata
    }

    /// Whether every item has been yielded.
    pub fn is_done(&self) -> bool {
        self.done && self.pending.is_empty()
    }

    /// Whether the items of the last chunk read have all been yielded.
    pub fn between_chunks(&self) -> bool {
        self.pending.is_empty()
    }

    /// The earliest log time a message not yet yielded can have, as far as the file
    /// tells: with the summary's chunk indexes, the earliest start of the chunks from the
    /// walk's position on; without them, the start of the last chunk read (the recorder
    /// writes chunks in time order). `u64::MAX` once the walk is done. Call it between
    /// chunks ([`Self::between_chunks`]).
    pub fn horizon(&self) -> u64 {
        if self.done {
            return u64::MAX;
        }
        if self.data_end.is_some() {
            let i = self
                .horizons
                .partition_point(|(offset, _)| *offset < self.pos);
            return self.horizons.get(i).map_or(u64::MAX, |h| h.1);
        }
        self.last_chunk_start.unwrap_or(0)
    }

    fn define(&mut self, i: Inner) {
        match i {
            Inner::Schema(id, name, enc, data) => {
                self.schemas.insert(id, (name, enc, data));
            }
            Inner::Channel(id, topic, enc, schema) => {
                self.channels.insert(id, (topic, enc, schema));
            }
            Inner::Message(_) | Inner::Other => {}
        }
    }

    /// Resolves a message's channel (`None`: a channel the file has not defined).
    pub fn resolve(&self, m: RawMessage) -> Option<RecordedMessage> {
        let (topic, _, _) = self.channels.get(&m.channel_id)?;
        Some(RecordedMessage {
            topic: topic.clone(),
            sequence: m.sequence,
            log_time: Nanos(m.log_time),
            publish_time: Nanos(m.publish_time),
            data: m.data,
        })
    }

    /// The topic of channel `id`, if defined so far.
    pub fn topic_of(&self, id: u16) -> Option<&str> {
        self.channels.get(&id).map(|(t, _, _)| t.as_str())
    }

    /// The channels defined so far, sorted by topic.
    pub fn channels(&self) -> Vec<ChannelInfo> {
        let mut out: Vec<ChannelInfo> = self
            .channels
            .values()
            .map(|(topic, enc, schema_id)| {
                let (schema_name, schema_encoding, schema_data) =
                    self.schemas.get(schema_id).cloned().unwrap_or_default();
                ChannelInfo {
                    topic: topic.clone(),
                    message_encoding: enc.clone(),
                    schema_name,
                    schema_encoding,
                    schema_data,
                }
            })
            .collect();
        out.sort_by(|a, b| a.topic.cmp(&b.topic));
        out
    }

    /// Ends the walk: what was wrong.
    pub fn finish(mut self) -> Damage {
        self.close_loss(None);
        self.damage
    }

    /// Ends the walk without giving it up: what was wrong.
    pub fn finish_ref(&mut self) -> Damage {
        self.close_loss(None);
        self.damage.clone()
    }

    /// Notes a problem found by the caller (it goes into the damage's problems).
    pub fn note_problem(&mut self, p: String) {
        self.damage.note(p);
    }

    /// The damage found so far (complete once the walk has ended).
    pub fn damage(&self) -> &Damage {
        &self.damage
    }

    /// Marks `bytes` of the file as lost (`chunk`: they held a chunk; `indexed`: the
    /// summary's index entry for it).
    fn lose(&mut self, bytes: u64, chunk: bool, indexed: Option<IndexedChunk>) {
        let last_good = self.last_good;
        let l = self.open_loss.get_or_insert(OpenLoss {
            range: LostRange {
                from: last_good.map(Nanos),
                to: None,
                chunks: 0,
                messages: 0,
                bytes: 0,
            },
            exact: None,
            all_indexed: true,
        });
        l.range.bytes += bytes;
        l.range.chunks += u64::from(chunk);
        match indexed {
            Some(c) => {
                let (a, b) = l.exact.unwrap_or((c.start, c.end));
                l.exact = Some((a.min(c.start), b.max(c.end)));
            }
            None => l.all_indexed = false,
        }
        self.damage.bytes_skipped += bytes;
    }

    fn close_loss(&mut self, next_good: Option<u64>) {
        let Some(mut l) = self.open_loss.take() else {
            return;
        };
        if let (true, Some((a, b))) = (l.all_indexed, l.exact) {
            l.range.from = Some(Nanos(a));
            l.range.to = Some(Nanos(b));
        } else {
            l.range.to = next_good.map(Nanos);
        }
        self.damage.lost.push(l.range);
    }

    /// Decodes the chunk record at `pos` (length `len`): its schemas, channels and messages.
    fn decode_chunk(
        &mut self,
        pos: usize,
        len: usize,
    ) -> Result<Result<Vec<Item>, String>, LimitError> {
        if len > self.limits.max_record_bytes {
            return Ok(Err(format!(
                "chunk length {len} exceeds the limit of {} bytes",
                self.limits.max_record_bytes
            )));
        }
        // The header's uncompressed size, checked before anything is decompressed.
        let Some(head) = self.src.get(pos + RECORD_HEADER, len.min(24)) else {
            return Ok(Err("the chunk cannot be read".into()));
        };
        let mut c = Cur { b: head };
        let (Some(_), Some(_), Some(uncompressed)) = (c.u64(), c.u64(), c.u64()) else {
            return Ok(Err("chunk header too short".into()));
        };
        if uncompressed > self.limits.max_record_bytes as u64 {
            return Ok(Err(format!(
                "chunk uncompressed_size {uncompressed} exceeds the limit of {} bytes",
                self.limits.max_record_bytes
            )));
        }
        self.decompressed = self.decompressed.saturating_add(uncompressed);
        if self.decompressed > self.limits.max_decompressed_bytes {
            return Err(LimitError {
                what: "the chunks' decompressed size in all",
                limit: self.limits.max_decompressed_bytes,
            });
        }
        let max_record_bytes = self.limits.max_record_bytes;
        let Some(record) = self.src.get(pos, RECORD_HEADER + len) else {
            return Ok(Err("the chunk cannot be read".into()));
        };
        let options = LinearReaderOptions::default()
            .with_skip_start_magic(true)
            .with_skip_end_magic(true)
            .with_prevalidate_chunk_crcs(true)
            .with_record_length_limit(max_record_bytes);
        let mut reader = LinearReader::new_with_options(options);
        let mut fed = 0;
        let mut out = Vec::new();
        let mut inner = Vec::new();
        loop {
            match reader.next_event() {
                None => break,
                Some(Err(e)) => return Ok(Err(e.to_string())),
                Some(Ok(LinearReadEvent::ReadRequest(n))) => {
                    let n = n.min(record.len() - fed);
                    reader.insert(n).copy_from_slice(&record[fed..fed + n]);
                    reader.notify_read(n);
                    fed += n;
                }
                Some(Ok(LinearReadEvent::Record { opcode, data })) => {
                    let parsed = match opcode {
                        op::SCHEMA => parse_schema(data),
                        op::CHANNEL => parse_channel(data),
                        op::MESSAGE => parse_message(data),
                        _ => Some(Inner::Other),
                    };
                    match parsed {
                        Some(i) => inner.push(i),
                        None => {
                            return Ok(Err(format!(
                                "a record (opcode {opcode:#04x}) does not parse"
                            )))
                        }
                    }
                }
            }
        }
        for i in inner {
            match i {
                Inner::Message(m) => out.push(Item::Message(m)),
                other => self.define(other),
            }
        }
        Ok(Ok(out))
    }

    /// Scans from `from` for the next record that validates; sets `pos` there (or to the
    /// end when there is none).
    fn resync_from(&mut self, from: usize) {
        let end = self.end();
        let budget = (self.src.len as u64)
            .saturating_mul(16)
            .saturating_add(1 << 20);
        let mut p = from;
        while p + RECORD_HEADER <= end {
            if self.resync_work > budget {
                self.damage
                    .problem("gave up resynchronising (work budget spent)".into());
                break;
            }
            self.resync_work += 1;
            if let Some((opcode, len)) = record_at(&mut self.src, p, end) {
                let file_len = self.src.len;
                let max = self.limits.max_record_bytes;
                let next_ok =
                    |w: &mut Window<'_>, q: usize| q == end || record_at(w, q, end).is_some();
                let ok = match opcode {
                    _ if len > max => false,
                    op::CHUNK => {
                        self.resync_work += len as u64;
                        match self.decode_chunk(p, len) {
                            Ok(Ok(items)) => {
                                self.prefetched = Some((p, items));
                                true
                            }
                            Ok(Err(_)) => false,
                            Err(_) => {
                                // The decompression budget is spent: stop here; the walk
                                // reports it when it meets this chunk.
                                true
                            }
                        }
                    }
                    op::METADATA | op::SCHEMA | op::CHANNEL => {
                        self.resync_work += len as u64;
                        let parsed =
                            self.src
                                .get(p + RECORD_HEADER, len)
                                .is_some_and(|data| match opcode {
                                    op::METADATA => parse_metadata(data).is_some(),
                                    op::SCHEMA => parse_schema(data).is_some(),
                                    _ => parse_channel(data).is_some(),
                                });
                        parsed && next_ok(&mut self.src, p + RECORD_HEADER + len)
                    }
                    op::DATA_END => len == 4 && next_ok(&mut self.src, p + RECORD_HEADER + len),
                    op::FOOTER => len == 20 && p + FOOTER_RECORD + MAGIC.len() == file_len,
                    _ => false,
                };
                if ok {
                    self.pos = p;
                    return;
                }
            }
            p += 1;
        }
        self.pos = end;
    }

    /// Skips a damaged record at `pos` whose stated length `len` may be wrong: to where
    /// the index or the length says the next record is, if one is there, else
    /// resynchronises.
    fn skip_damaged(&mut self, pos: usize, len: Option<usize>, chunk: bool) {
        let end = self.end();
        let indexed = self.known.get(&pos).copied();
        let mut is_record = |q: usize| q == end || record_at(&mut self.src, q, end).is_some();
        let by_index = indexed
            .and_then(|c| usize::try_from(c.length).ok())
            .and_then(|l| pos.checked_add(l))
            .filter(|q| *q > pos && *q <= end && is_record(*q));
        let by_len = len
            .and_then(|l| pos.checked_add(RECORD_HEADER + l))
            .filter(|q| is_record(*q));
        match by_index.or(by_len) {
            Some(q) => {
                self.pos = q;
            }
            None => self.resync_from(pos + 1),
        }
        let q = self.pos;
        if chunk {
            self.damage.chunks_skipped += 1;
        }
        self.lose((q - pos) as u64, chunk, indexed);
    }

    fn commit_chunk(&mut self, items: Vec<Item>) -> Result<(), LimitError> {
        let mut first = None;
        let mut last = None;
        for it in &items {
            if let Item::Message(m) = it {
                self.messages += 1;
                self.message_bytes = self.message_bytes.saturating_add(m.data.len() as u64);
                first.get_or_insert(m.log_time);
                last = Some(last.map_or(m.log_time, |l: u64| l.max(m.log_time)));
            }
        }
        if self.messages > self.limits.max_messages {
            return Err(LimitError {
                what: "the number of messages",
                limit: self.limits.max_messages,
            });
        }
        if self.message_bytes > self.limits.max_message_bytes {
            return Err(LimitError {
                what: "the messages' payload in all",
                limit: self.limits.max_message_bytes,
            });
        }
        if let Some(f) = first {
            self.close_loss(Some(f));
            self.last_good = last;
            let min = items
                .iter()
                .filter_map(|it| match it {
                    Item::Message(m) => Some(m.log_time),
                    Item::Metadata(..) => None,
                })
                .min()
                .unwrap_or(f);
            self.last_chunk_start = Some(min);
        }
        self.pending.extend(items);
        Ok(())
    }

    /// The next item, `None` at the end of the walk.
    pub fn next_item(&mut self) -> Result<Option<Item>, LimitError> {
        loop {
            if let Some(it) = self.pending.pop_front() {
                return Ok(Some(it));
            }
            if self.done {
                return Ok(None);
            }
            self.step()?;
        }
    }

    /// One record of the walk.
    fn step(&mut self) -> Result<(), LimitError> {
        let end = self.end();
        let pos = self.pos;
        if pos >= end {
            self.done = true;
            if self.data_end.is_some() {
                self.damage.finished = true;
            } else if !self.damage.finished && self.damage.truncated.is_none() {
                self.damage.truncated = Some(match &self.src.failed {
                    Some(why) => format!("after {pos} bytes: {why}"),
                    None => format!("after {} bytes: no footer", self.src.len),
                });
            }
            return Ok(());
        }
        let Some((opcode, len)) = record_at(&mut self.src, pos, end) else {
            // A header that does not fit: the file stops here, or this record is damaged.
            let stated = self
                .src
                .get(pos + 1, RECORD_HEADER - 1)
                .and_then(|h| h.try_into().ok())
                .map(u64::from_le_bytes);
            let problem = match (&self.src.failed, stated) {
                (Some(why), _) => why.clone(),
                (None, Some(l)) => {
                    format!("the record at byte {pos} (length {l}) runs past the end")
                }
                (None, None) => format!(
                    "the file stops at byte {} inside a record header",
                    self.src.len
                ),
            };
            let indexed = self.known.contains_key(&pos);
            self.skip_damaged(pos, None, indexed);
            if self.pos >= end && self.data_end.is_none() {
                // Nothing valid after it: an unfinished file.
                self.damage.truncated = Some(format!("after {pos} bytes: {problem}"));
                self.done = true;
            } else {
                self.damage.problem(problem);
            }
            return Ok(());
        };
        let next = pos + RECORD_HEADER + len;
        if len > self.limits.max_record_bytes {
            self.damage.problem(format!(
                "the record at byte {pos} (opcode {opcode:#04x}, length {len}) exceeds the limit of {} bytes",
                self.limits.max_record_bytes
            ));
            self.skip_damaged(pos, Some(len), opcode == op::CHUNK);
            return Ok(());
        }
        // Every record but a chunk (read by `decode_chunk`) is small: copied out.
        let data: Vec<u8> = if opcode == op::CHUNK {
            Vec::new()
        } else {
            match self.src.get(pos + RECORD_HEADER, len) {
                Some(d) => d.to_vec(),
                None => {
                    let why = self.src.failed.clone().unwrap_or_default();
                    self.damage.truncated = Some(format!("after {pos} bytes: {why}"));
                    self.done = true;
                    return Ok(());
                }
            }
        };
        let data = data.as_slice();
        match opcode {
            op::CHUNK => {
                self.after_lost_chunk = false;
                let decoded = match self.prefetched.take() {
                    Some((p, items)) if p == pos => Ok(items),
                    _ => self.decode_chunk(pos, len)?,
                };
                match decoded {
                    Ok(items) => {
                        self.pos = next;
                        self.commit_chunk(items)?;
                    }
                    Err(why) => {
                        self.damage.problem(format!("chunk at byte {pos}: {why}"));
                        self.after_lost_chunk = true;
                        self.skip_damaged(pos, Some(len), true);
                    }
                }
            }
            op::MESSAGE_INDEX => {
                if self.after_lost_chunk {
                    if let Some(n) = message_index_entries(data) {
                        self.damage.messages_skipped += n;
                        if let Some(l) = self.open_loss.as_mut() {
                            l.range.messages += n;
                        }
                    }
                }
                self.pos = next;
            }
            op::SCHEMA | op::CHANNEL | op::MESSAGE => {
                let parsed = match opcode {
                    op::SCHEMA => parse_schema(data),
                    op::CHANNEL => parse_channel(data),
                    _ => parse_message(data),
                };
                match parsed {
                    Some(Inner::Message(m)) => {
                        self.pos = next;
                        self.commit_chunk(vec![Item::Message(m)])?;
                    }
                    Some(i) => {
                        self.define(i);
                        self.pos = next;
                    }
                    None => {
                        self.damage.problem(format!(
                            "the record at byte {pos} (opcode {opcode:#04x}) does not parse"
                        ));
                        self.skip_damaged(pos, None, false);
                    }
                }
            }
            op::METADATA => match parse_metadata(data) {
                Some((name, map)) => {
                    self.pending.push_back(Item::Metadata(name, map));
                    self.pos = next;
                }
                None => {
                    self.damage
                        .problem(format!("the metadata record at byte {pos} does not parse"));
                    self.skip_damaged(pos, None, false);
                }
            },
            op::FOOTER => {
                if len == 20
                    && next + MAGIC.len() == self.src.len
                    && self.src.get(next, MAGIC.len()) == Some(MAGIC.as_slice())
                {
                    self.damage.finished = true;
                } else {
                    self.damage.truncated = Some(format!("after {next} bytes: no end magic"));
                }
                self.done = true;
            }
            op::DATA_END => {
                self.pos = next;
                if self.data_end.is_some() {
                    self.damage.finished = true;
                    self.done = true;
                }
            }
            _ => self.pos = next,
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::writer::tests::{batch, batch_time, recording};
    use pumpbench_host_core::topics::{RawBatch, Topic};

    const N: u32 = 300;

    /// The raw batches salvaged, with their log times, ns.
    fn batches(s: &Salvaged) -> Vec<(u64, RawBatch)> {
        s.messages
            .iter()
            .filter(|m| m.topic() == Some(Topic::UnitRawBatch))
            .map(|m| (m.log_time.0, serde_json::from_slice(&m.data).unwrap()))
            .collect()
    }

    /// The batches written whose log time lies in `keep`.
    fn written(keep: impl Fn(u64) -> bool) -> Vec<(u64, RawBatch)> {
        (0..N)
            .filter(|&i| keep(batch_time(i).0))
            .map(|i| (batch_time(i).0, batch(i)))
            .collect()
    }

    fn chunk_indexes(bytes: &[u8]) -> Vec<mcap::records::ChunkIndex> {
        let summary = mcap::Summary::read(bytes).unwrap().expect("a summary");
        assert!(summary.chunk_indexes.len() >= 10);
        summary.chunk_indexes
    }

    #[test]
    fn a_file_cut_inside_a_chunk_gives_every_whole_chunk_before_it() {
        let bytes = recording(N);
        let chunks = chunk_indexes(&bytes);
        let k = chunks.len() / 2;
        let c = &chunks[k];
        let cut = (c.chunk_start_offset + c.chunk_length / 2) as usize;
        let s = salvage_bytes(&bytes[..cut], &ReadLimits::default()).unwrap();
        // Every batch of the chunks before the cut one (by the intact file's index), in
        // order, decoded as written; none of the cut chunk's.
        let last_whole_ns = chunks[k - 1].message_end_time;
        assert_eq!(batches(&s), written(|t| t <= last_whole_ns));
        // The report: unfinished, stopped where the cut chunk starts, its bytes lost from
        // the last message read to the end, no whole chunk skipped.
        let d = &s.damage;
        assert!(!d.finished && !d.used_index && !d.is_intact(), "{d:?}");
        assert!(!d.has_losses(), "only the unfinished tail is lost: {d:?}");
        let why = d.truncated.as_deref().expect("says where the file stops");
        assert!(
            why.starts_with(&format!("after {} bytes", c.chunk_start_offset)),
            "{why}"
        );
        let tail = cut as u64 - c.chunk_start_offset;
        assert_eq!(d.bytes_skipped, tail, "{d:?}");
        assert_eq!(d.chunks_skipped, 0, "{d:?}");
        assert_eq!(
            d.lost,
            [LostRange {
                from: Some(Nanos(last_whole_ns)),
                to: None,
                chunks: 0,
                messages: 0,
                bytes: tail,
            }]
        );
        // The metadata written before the first chunk survives; the recorder's counters
        // (written at the close) do not.
        assert!(s.metadata.contains_key(crate::METADATA_RUN_CONFIG));
        assert!(!s.metadata.contains_key(crate::METADATA_RECORDER));
    }

    #[test]
    fn a_file_cut_between_chunks_loses_nothing_but_its_end() {
        let bytes = recording(N);
        let chunks = chunk_indexes(&bytes);
        let k = chunks.len() / 3;
        let cut = (chunks[k].chunk_start_offset + chunks[k].chunk_length) as usize;
        let s = salvage_bytes(&bytes[..cut], &ReadLimits::default()).unwrap();
        let last_ns = chunks[k].message_end_time;
        assert_eq!(batches(&s), written(|t| t <= last_ns));
        assert!(s.damage.truncated.is_some() && !s.damage.has_losses());
        assert_eq!(s.damage.chunks_skipped, 0);
    }

    #[test]
    fn a_damaged_middle_chunk_is_skipped_and_its_time_reported() {
        let mut bytes = recording(N);
        let chunks = chunk_indexes(&bytes);
        let k = chunks.len() / 2;
        let c = &chunks[k];
        // A byte in the chunk's compressed records.
        let at = (c.chunk_start_offset + c.chunk_length - 8) as usize;
        bytes[at] ^= 0x5a;
        let s = salvage_bytes(&bytes, &ReadLimits::default()).unwrap();
        let (from, to) = (c.message_start_time, c.message_end_time);
        assert_eq!(batches(&s), written(|t| t < from || t > to));
        let d = &s.damage;
        assert!(d.finished && d.used_index && d.has_losses(), "{d:?}");
        assert_eq!(d.chunks_skipped, 1, "{d:?}");
        assert_eq!(d.lost.len(), 1, "{d:?}");
        assert_eq!(
            (d.lost[0].from, d.lost[0].to),
            (Some(Nanos(from)), Some(Nanos(to)))
        );
        assert_eq!(d.lost[0].chunks, 1);
        assert_eq!(d.lost[0].bytes, c.chunk_length, "{d:?}");
        assert!(!d.problems.is_empty());
        // Everything else is there, the recorder's counters included.
        assert!(s.metadata.contains_key(crate::METADATA_RECORDER));
        // Cut after the damaged chunk, the file is unfinished and still has lost data.
        let cut = (chunks[k + 2].chunk_start_offset + chunks[k + 2].chunk_length / 2) as usize;
        let d = salvage_bytes(&bytes[..cut], &ReadLimits::default())
            .unwrap()
            .damage;
        assert!(d.truncated.is_some() && d.lost.len() == 2, "{d:?}");
        assert!(d.has_losses(), "{d:?}");
    }

    #[test]
    fn the_budget_stops_a_read_and_names_the_limit() {
        let bytes = recording(N);
        let limits = ReadLimits {
            max_messages: 10,
            ..ReadLimits::default()
        };
        let e = salvage_bytes(&bytes, &limits).unwrap_err();
        assert_eq!(e.limit, 10);
        assert!(e.to_string().contains("exceeds the limit of 10"), "{e}");
        // Within the budget, the same file reads whole.
        let limits = ReadLimits {
            max_messages: u64::from(N),
            ..ReadLimits::default()
        };
        assert_eq!(
            batches(&salvage_bytes(&bytes, &limits).unwrap()).len(),
            N as usize
        );
    }

    #[test]
    fn bytes_that_are_not_a_recording_give_no_message_and_a_report() {
        for bytes in [&b""[..], &b"not an mcap file at all"[..], &MAGIC[..]] {
            let s = salvage_bytes(bytes, &ReadLimits::default()).unwrap();
            assert!(s.messages.is_empty());
            assert!(!s.damage.is_intact(), "{:?}", s.damage);
        }
    }
}
