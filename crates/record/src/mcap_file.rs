//! The recorder's MCAP file writer: zstd chunks written whole, and memory that stays flat
//! however long the file grows.
//!
//! Why not `mcap::Writer`: it keeps one chunk index (about 130 bytes with its strings) per
//! chunk in memory until it writes the summary, and the recorder closes a chunk every
//! `flush_interval` (0.5 s) so that a killed run loses at most that much; a one-file run
//! grew 1.3–1.8 MB per hour from that alone (docs/BENCHMARKS.md §"Runs that last a day").
//! This writer puts a fixed 48-byte entry per chunk into a spill file beside the recording
//! (unlinked as soon as it is open, so nothing is left behind, not even after a crash) and
//! reads the entries back when it writes the summary. Everything else it keeps is bounded
//! by the number of topics and metadata records.
//!
//! The records are laid out as the MCAP specification (mcap.dev/spec, format version 0)
//! defines them, in this order:
//!
//! ```text
//! magic Header Metadata… Schema… Channel… (Chunk | Metadata)… DataEnd
//! summary: Schema… Channel… Statistics ChunkIndex… MetadataIndex… SummaryOffset… Footer magic
//! ```
//!
//! Schemas and channels are written once, outside the chunks, before the first message.
//! Chunks hold Message records only and carry the CRC of their uncompressed records; the
//! data section's CRC is in DataEnd and the summary's in the Footer. No message indexes
//! (readers find every message through the chunk indexes). The tests read the files with
//! the `mcap` crate's strict, summary and streaming readers; CI reads them with the Python
//! `mcap` package's indexed and streaming readers.

use std::{
    collections::BTreeMap,
    fs::{File, OpenOptions},
    io::{self, BufReader, BufWriter, Read, Seek, SeekFrom, Write},
    path::Path,
};

use mcap::{records::op, McapError};

/// The compression name in chunk headers and chunk indexes.
const ZSTD: &str = "zstd";
/// Bytes of one spilled chunk index entry (six little-endian u64).
const ENTRY_BYTES: usize = 48;
/// Opcode and record length before every record body.
const RECORD_PREFIX_BYTES: u64 = 9;

/// Where the chunk index entries wait for the summary.
pub(crate) enum IndexSpill {
    /// In memory (48 bytes per chunk): sinks that are not files, and the fallback.
    Memory(Vec<u8>),
    /// In an unlinked file, through a small buffer: memory stays flat.
    File(BufWriter<File>),
}

impl IndexSpill {
    /// A spill file in the directory of `recording` (the same file system, so no RAM-backed
    /// `/tmp`), removed from the directory at once. Falls back to memory, with a warning,
    /// when the directory refuses the file.
    pub(crate) fn beside(recording: &Path) -> IndexSpill {
        let name = recording
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let path = recording.with_file_name(format!(".{name}.{}.chunk-index", std::process::id()));
        let opened = OpenOptions::new()
            .read(true)
            .write(true)
            .create_new(true)
            .open(&path)
            .and_then(|file| std::fs::remove_file(&path).map(|()| file));
        match opened {
            Ok(file) => IndexSpill::File(BufWriter::with_capacity(8 * 1024, file)),
            Err(err) => {
                let _ = std::fs::remove_file(&path);
                tracing::warn!(
                    target: "pumpbench",
                    "recorder: no chunk-index spill file {} ({err}); keeping the index in memory (48 bytes per chunk)",
                    path.display()
                );
                IndexSpill::Memory(Vec::new())
            }
        }
    }

    fn push(&mut self, entry: &[u8; ENTRY_BYTES]) -> io::Result<()> {
        match self {
            IndexSpill::Memory(v) => {
                v.extend_from_slice(entry);
                Ok(())
            }
            IndexSpill::File(w) => w.write_all(entry),
        }
    }

    /// Calls `f` with every entry, in the order pushed.
    fn drain(self, mut f: impl FnMut(&[u8; ENTRY_BYTES]) -> io::Result<()>) -> io::Result<()> {
        let mut entry = [0u8; ENTRY_BYTES];
        match self {
            IndexSpill::Memory(v) => {
                for chunk in v.chunks_exact(ENTRY_BYTES) {
                    entry.copy_from_slice(chunk);
                    f(&entry)?;
                }
                Ok(())
            }
            IndexSpill::File(w) => {
                let mut file = w.into_inner().map_err(|e| e.into_error())?;
                let len = file.stream_position()?;
                file.seek(SeekFrom::Start(0))?;
                let mut reader = BufReader::with_capacity(8 * 1024, file);
                for _ in 0..len / ENTRY_BYTES as u64 {
                    reader.read_exact(&mut entry)?;
                    f(&entry)?;
                }
                Ok(())
            }
        }
    }
}

/// One chunk's index entry, as spilled.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct ChunkEntry {
    message_start_time: u64,
    message_end_time: u64,
    chunk_start_offset: u64,
    chunk_length: u64,
    compressed_size: u64,
    uncompressed_size: u64,
}

impl ChunkEntry {
    fn to_bytes(self) -> [u8; ENTRY_BYTES] {
        let mut out = [0u8; ENTRY_BYTES];
        let fields = [
            self.message_start_time,
            self.message_end_time,
            self.chunk_start_offset,
            self.chunk_length,
            self.compressed_size,
            self.uncompressed_size,
        ];
        for (slot, v) in out.chunks_exact_mut(8).zip(fields) {
            slot.copy_from_slice(&v.to_le_bytes());
        }
        out
    }

    fn from_bytes(b: &[u8; ENTRY_BYTES]) -> ChunkEntry {
        let f = |i: usize| {
            let mut w = [0u8; 8];
            w.copy_from_slice(&b[i * 8..i * 8 + 8]);
            u64::from_le_bytes(w)
        };
        ChunkEntry {
            message_start_time: f(0),
            message_end_time: f(1),
            chunk_start_offset: f(2),
            chunk_length: f(3),
            compressed_size: f(4),
            uncompressed_size: f(5),
        }
    }
}

/// A sink that knows its position and the CRC-32 of what went through it.
struct Tracked<W> {
    inner: W,
    position: u64,
    crc: crc32fast::Hasher,
}

impl<W: Write> Tracked<W> {
    fn put(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.inner.write_all(bytes)?;
        self.position += bytes.len() as u64;
        self.crc.update(bytes);
        Ok(())
    }

    /// An opcode and a record length (the body follows).
    fn prefix(&mut self, opcode: u8, body_len: u64) -> io::Result<()> {
        let mut prefix = [0u8; RECORD_PREFIX_BYTES as usize];
        prefix[0] = opcode;
        prefix[1..].copy_from_slice(&body_len.to_le_bytes());
        self.put(&prefix)
    }

    /// A whole record.
    fn record(&mut self, opcode: u8, body: &[u8]) -> io::Result<()> {
        self.prefix(opcode, body.len() as u64)?;
        self.put(body)
    }
}

struct SchemaEntry {
    id: u16,
    name: String,
    encoding: String,
    data: Vec<u8>,
}

struct ChannelEntry {
    id: u16,
    schema_id: u16,
    topic: String,
    message_encoding: String,
}

/// The writer. Methods after a failed write return
/// [`McapError::AttemptedWriteAfterFailure`].
pub(crate) struct McapFile<W: Write> {
    out: Tracked<W>,
    compressor: zstd::bulk::Compressor<'static>,
    /// The open chunk's Message records, uncompressed (capacity reused).
    chunk: Vec<u8>,
    chunk_bounds: Option<(u64, u64)>,
    /// Compressed chunk (capacity reused).
    compressed: Vec<u8>,
    chunk_size_bytes: usize,
    schemas: Vec<SchemaEntry>,
    channels: Vec<ChannelEntry>,
    message_counts: BTreeMap<u16, u64>,
    bounds: Option<(u64, u64)>,
    chunk_count: u32,
    /// (offset, length, name) of every Metadata record: a handful per file.
    metadata_indexes: Vec<(u64, u64, String)>,
    spill: IndexSpill,
    failed: bool,
}

/// Appends an MCAP string (u32 byte length, UTF-8).
fn put_str(buf: &mut Vec<u8>, s: &str) {
    buf.extend_from_slice(&(s.len() as u32).to_le_bytes());
    buf.extend_from_slice(s.as_bytes());
}

/// Appends an MCAP `Map<string, string>` (u32 byte length of the entries).
fn put_str_map(buf: &mut Vec<u8>, map: &BTreeMap<String, String>) {
    let len: usize = map.iter().map(|(k, v)| 8 + k.len() + v.len()).sum();
    buf.extend_from_slice(&(len as u32).to_le_bytes());
    for (k, v) in map {
        put_str(buf, k);
        put_str(buf, v);
    }
}

fn schema_body(s: &SchemaEntry) -> Vec<u8> {
    let mut body = Vec::with_capacity(16 + s.name.len() + s.encoding.len() + s.data.len());
    body.extend_from_slice(&s.id.to_le_bytes());
    put_str(&mut body, &s.name);
    put_str(&mut body, &s.encoding);
    body.extend_from_slice(&(s.data.len() as u32).to_le_bytes());
    body.extend_from_slice(&s.data);
    body
}

fn channel_body(c: &ChannelEntry) -> Vec<u8> {
    let mut body = Vec::with_capacity(16 + c.topic.len() + c.message_encoding.len());
    body.extend_from_slice(&c.id.to_le_bytes());
    body.extend_from_slice(&c.schema_id.to_le_bytes());
    put_str(&mut body, &c.topic);
    put_str(&mut body, &c.message_encoding);
    put_str_map(&mut body, &BTreeMap::new());
    body
}

impl<W: Write> McapFile<W> {
    /// Writes the magic and the Header record. `zstd_level` 0 is zstd's default;
    /// `zstd_threads` 0 compresses on the calling thread.
    pub(crate) fn new(
        inner: W,
        library: &str,
        chunk_size_bytes: u64,
        zstd_level: u32,
        zstd_threads: u32,
        spill: IndexSpill,
    ) -> Result<Self, McapError> {
        let mut compressor = zstd::bulk::Compressor::new(zstd_level.min(22) as i32)?;
        if zstd_threads > 0 {
            compressor.set_parameter(zstd::zstd_safe::CParameter::NbWorkers(zstd_threads))?;
        }
        let mut w = McapFile {
            out: Tracked {
                inner,
                position: 0,
                crc: crc32fast::Hasher::new(),
            },
            compressor,
            chunk: Vec::new(),
            chunk_bounds: None,
            compressed: Vec::new(),
            chunk_size_bytes: usize::try_from(chunk_size_bytes).unwrap_or(usize::MAX),
            schemas: Vec::new(),
            channels: Vec::new(),
            message_counts: BTreeMap::new(),
            bounds: None,
            chunk_count: 0,
            metadata_indexes: Vec::new(),
            spill,
            failed: false,
        };
        w.guard(|w| {
            w.out.put(mcap::MAGIC)?;
            let mut body = Vec::new();
            put_str(&mut body, ""); // profile
            put_str(&mut body, library);
            w.record(op::HEADER, &body)
        })?;
        Ok(w)
    }

    /// Runs `f`, and marks the writer failed if it fails.
    fn guard<T>(&mut self, f: impl FnOnce(&mut Self) -> io::Result<T>) -> Result<T, McapError> {
        if self.failed {
            return Err(McapError::AttemptedWriteAfterFailure);
        }
        f(self).map_err(|e| {
            self.failed = true;
            McapError::Io(e)
        })
    }

    /// Writes one record outside any chunk.
    fn record(&mut self, opcode: u8, body: &[u8]) -> io::Result<()> {
        self.out.record(opcode, body)
    }

    /// Writes a Schema record (ids from 1; 0 means "no schema" in MCAP) and returns its id.
    pub(crate) fn add_schema(
        &mut self,
        name: &str,
        encoding: &str,
        data: &[u8],
    ) -> Result<u16, McapError> {
        let id = u16::try_from(self.schemas.len() + 1).map_err(|_| McapError::TooManySchemas)?;
        let entry = SchemaEntry {
            id,
            name: name.to_string(),
            encoding: encoding.to_string(),
            data: data.to_vec(),
        };
        self.guard(|w| {
            w.close_chunk()?;
            w.record(op::SCHEMA, &schema_body(&entry))
        })?;
        self.schemas.push(entry);
        Ok(id)
    }

    /// Writes a Channel record (no channel metadata) and returns its id.
    pub(crate) fn add_channel(
        &mut self,
        schema_id: u16,
        topic: &str,
        message_encoding: &str,
    ) -> Result<u16, McapError> {
        let id = u16::try_from(self.channels.len()).map_err(|_| McapError::TooManyChannels)?;
        let entry = ChannelEntry {
            id,
            schema_id,
            topic: topic.to_string(),
            message_encoding: message_encoding.to_string(),
        };
        self.guard(|w| {
            w.close_chunk()?;
            w.record(op::CHANNEL, &channel_body(&entry))
        })?;
        self.message_counts.insert(id, 0);
        self.channels.push(entry);
        Ok(id)
    }

    /// Adds a Message record to the open chunk; closes the chunk once it holds
    /// `chunk_size_bytes`.
    pub(crate) fn write_message(
        &mut self,
        channel_id: u16,
        sequence: u32,
        log_time: u64,
        publish_time: u64,
        data: &[u8],
    ) -> Result<(), McapError> {
        if self.failed {
            return Err(McapError::AttemptedWriteAfterFailure);
        }
        let Some(count) = self.message_counts.get_mut(&channel_id) else {
            return Err(McapError::UnknownChannel(sequence, channel_id));
        };
        *count += 1;
        let body_len = 2 + 4 + 8 + 8 + data.len() as u64;
        self.chunk.push(op::MESSAGE);
        self.chunk.extend_from_slice(&body_len.to_le_bytes());
        self.chunk.extend_from_slice(&channel_id.to_le_bytes());
        self.chunk.extend_from_slice(&sequence.to_le_bytes());
        self.chunk.extend_from_slice(&log_time.to_le_bytes());
        self.chunk.extend_from_slice(&publish_time.to_le_bytes());
        self.chunk.extend_from_slice(data);
        let widen = |b: Option<(u64, u64)>| match b {
            None => (log_time, log_time),
            Some((lo, hi)) => (lo.min(log_time), hi.max(log_time)),
        };
        self.chunk_bounds = Some(widen(self.chunk_bounds));
        self.bounds = Some(widen(self.bounds));
        if self.chunk.len() >= self.chunk_size_bytes {
            self.guard(Self::close_chunk)?;
        }
        Ok(())
    }

    /// Writes a Metadata record (closing the open chunk first: records in the data section
    /// stay in time order).
    pub(crate) fn write_metadata(
        &mut self,
        name: &str,
        entries: &BTreeMap<String, String>,
    ) -> Result<(), McapError> {
        self.guard(|w| {
            w.close_chunk()?;
            let mut body = Vec::new();
            put_str(&mut body, name);
            put_str_map(&mut body, entries);
            let offset = w.out.position;
            w.record(op::METADATA, &body)?;
            w.metadata_indexes.push((
                offset,
                RECORD_PREFIX_BYTES + body.len() as u64,
                name.to_string(),
            ));
            Ok(())
        })
    }

    /// Closes the open chunk (if it holds anything) and hands everything to the sink's
    /// underlying writer (`Write::flush`).
    pub(crate) fn flush(&mut self) -> Result<(), McapError> {
        self.guard(|w| {
            w.close_chunk()?;
            w.out.inner.flush()
        })
    }

    /// Compresses and writes the open chunk, and spills its index entry.
    fn close_chunk(&mut self) -> io::Result<()> {
        let Some((start, end)) = self.chunk_bounds.take() else {
            return Ok(());
        };
        let uncompressed_crc = crc32fast::hash(&self.chunk);
        self.compressed.clear();
        self.compressed
            .reserve(zstd::compress_bound(self.chunk.len()));
        self.compressor
            .compress_to_buffer(&self.chunk, &mut self.compressed)?;
        let mut header = Vec::with_capacity(48);
        header.extend_from_slice(&start.to_le_bytes());
        header.extend_from_slice(&end.to_le_bytes());
        header.extend_from_slice(&(self.chunk.len() as u64).to_le_bytes());
        header.extend_from_slice(&uncompressed_crc.to_le_bytes());
        put_str(&mut header, ZSTD);
        header.extend_from_slice(&(self.compressed.len() as u64).to_le_bytes());
        let body_len = header.len() as u64 + self.compressed.len() as u64;
        let offset = self.out.position;
        self.out.prefix(op::CHUNK, body_len)?;
        self.out.put(&header)?;
        let compressed = std::mem::take(&mut self.compressed);
        let written = self.out.put(&compressed);
        self.compressed = compressed;
        written?;
        self.spill.push(
            &ChunkEntry {
                message_start_time: start,
                message_end_time: end,
                chunk_start_offset: offset,
                chunk_length: RECORD_PREFIX_BYTES + body_len,
                compressed_size: self.compressed.len() as u64,
                uncompressed_size: self.chunk.len() as u64,
            }
            .to_bytes(),
        )?;
        self.chunk_count += 1;
        self.chunk.clear();
        Ok(())
    }

    /// Closes the last chunk, writes DataEnd, the summary, the footer and the closing magic,
    /// flushes, and returns the sink.
    pub(crate) fn finish(mut self) -> Result<W, McapError> {
        self.guard(Self::close_chunk)?;
        let McapFile {
            mut out,
            schemas,
            channels,
            message_counts,
            bounds,
            chunk_count,
            metadata_indexes,
            spill,
            ..
        } = self;
        let result: io::Result<()> = (|| {
            let data_crc = out.crc.clone().finalize();
            out.record(op::DATA_END, &data_crc.to_le_bytes())?;
            // The summary section: its CRC starts here.
            out.crc = crc32fast::Hasher::new();
            let summary_start = out.position;
            let mut groups: Vec<(u8, u64, u64)> = Vec::new();
            let group =
                |out: &mut Tracked<W>, opcode: u8, start: u64, groups: &mut Vec<(u8, u64, u64)>| {
                    if out.position > start {
                        groups.push((opcode, start, out.position - start));
                    }
                };

            let start = out.position;
            for s in &schemas {
                out.record(op::SCHEMA, &schema_body(s))?;
            }
            group(&mut out, op::SCHEMA, start, &mut groups);

            let start = out.position;
            for c in &channels {
                out.record(op::CHANNEL, &channel_body(c))?;
            }
            group(&mut out, op::CHANNEL, start, &mut groups);

            let start = out.position;
            let (t0, t1) = bounds.unwrap_or((0, 0));
            let mut body = Vec::new();
            body.extend_from_slice(&message_counts.values().sum::<u64>().to_le_bytes());
            body.extend_from_slice(&(schemas.len() as u16).to_le_bytes());
            body.extend_from_slice(&(channels.len() as u32).to_le_bytes());
            body.extend_from_slice(&0u32.to_le_bytes()); // attachments
            body.extend_from_slice(&(metadata_indexes.len() as u32).to_le_bytes());
            body.extend_from_slice(&chunk_count.to_le_bytes());
            body.extend_from_slice(&t0.to_le_bytes());
            body.extend_from_slice(&t1.to_le_bytes());
            body.extend_from_slice(&((message_counts.len() * 10) as u32).to_le_bytes());
            for (id, n) in &message_counts {
                body.extend_from_slice(&id.to_le_bytes());
                body.extend_from_slice(&n.to_le_bytes());
            }
            out.record(op::STATISTICS, &body)?;
            group(&mut out, op::STATISTICS, start, &mut groups);

            let start = out.position;
            spill.drain(|bytes| {
                let e = ChunkEntry::from_bytes(bytes);
                let mut body = Vec::with_capacity(80);
                body.extend_from_slice(&e.message_start_time.to_le_bytes());
                body.extend_from_slice(&e.message_end_time.to_le_bytes());
                body.extend_from_slice(&e.chunk_start_offset.to_le_bytes());
                body.extend_from_slice(&e.chunk_length.to_le_bytes());
                body.extend_from_slice(&0u32.to_le_bytes()); // message index offsets: none
                body.extend_from_slice(&0u64.to_le_bytes()); // message index length
                put_str(&mut body, ZSTD);
                body.extend_from_slice(&e.compressed_size.to_le_bytes());
                body.extend_from_slice(&e.uncompressed_size.to_le_bytes());
                out.record(op::CHUNK_INDEX, &body)
            })?;
            group(&mut out, op::CHUNK_INDEX, start, &mut groups);

            let start = out.position;
            for (offset, length, name) in &metadata_indexes {
                let mut body = Vec::with_capacity(20 + name.len());
                body.extend_from_slice(&offset.to_le_bytes());
                body.extend_from_slice(&length.to_le_bytes());
                put_str(&mut body, name);
                out.record(op::METADATA_INDEX, &body)?;
            }
            group(&mut out, op::METADATA_INDEX, start, &mut groups);

            let summary_offset_start = out.position;
            for (opcode, start, length) in &groups {
                let mut body = Vec::with_capacity(17);
                body.push(*opcode);
                body.extend_from_slice(&start.to_le_bytes());
                body.extend_from_slice(&length.to_le_bytes());
                out.record(op::SUMMARY_OFFSET, &body)?;
            }

            // The footer's CRC covers the summary section and the footer up to itself.
            let mut footer = Vec::with_capacity(16);
            footer.extend_from_slice(&summary_start.to_le_bytes());
            footer.extend_from_slice(&summary_offset_start.to_le_bytes());
            out.prefix(op::FOOTER, 20)?;
            out.put(&footer)?;
            let summary_crc = out.crc.clone().finalize();
            out.put(&summary_crc.to_le_bytes())?;
            out.put(mcap::MAGIC)?;
            out.inner.flush()
        })();
        result.map_err(McapError::Io)?;
        Ok(out.inner)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};
    use proptest::prelude::*;

    /// (channel index, log time, payload) of one message.
    type Msg = (usize, u64, Vec<u8>);

    /// Writes `topics` channels and `msgs`, flushing after every `flush_every` messages and
    /// writing a metadata record at `meta_at`, into memory.
    fn write(
        topics: usize,
        msgs: &[Msg],
        chunk_size_bytes: u64,
        flush_every: usize,
        meta_at: usize,
        spill: IndexSpill,
    ) -> Vec<u8> {
        let mut w = McapFile::new(Vec::new(), "test", chunk_size_bytes, 0, 0, spill).unwrap();
        let mut ids = Vec::new();
        for t in 0..topics {
            let s = w.add_schema(&format!("S{t}"), "jsonschema", b"{}").unwrap();
            ids.push(w.add_channel(s, &format!("/t{t}"), "json").unwrap());
        }
        w.write_metadata("first", &BTreeMap::from([("k".into(), "v".into())]))
            .unwrap();
        for (i, (c, t, data)) in msgs.iter().enumerate() {
            if i == meta_at {
                w.write_metadata("middle", &BTreeMap::new()).unwrap();
            }
            w.write_message(ids[*c], i as u32, *t, t + 1, data).unwrap();
            if flush_every > 0 && (i + 1) % flush_every == 0 {
                w.flush().unwrap();
            }
        }
        w.finish().unwrap()
    }

    /// Every record through mcap's linear reader with every CRC checked; returns the
    /// messages as (topic, sequence, log time, publish time, data).
    fn read_linear(bytes: &[u8]) -> Vec<(String, u32, u64, u64, Vec<u8>)> {
        let options = LinearReaderOptions::default()
            .with_validate_chunk_crcs(true)
            .with_validate_data_section_crc(true)
            .with_validate_summary_section_crc(true)
            .with_check_finishes_after_end_magic(true);
        let mut reader = LinearReader::new_with_options(options);
        let mut rest = bytes;
        let mut channels = BTreeMap::new();
        let mut out = Vec::new();
        while let Some(event) = reader.next_event() {
            match event.expect("a valid record") {
                LinearReadEvent::ReadRequest(n) => {
                    let n = n.min(rest.len());
                    reader.insert(n).copy_from_slice(&rest[..n]);
                    reader.notify_read(n);
                    rest = &rest[n..];
                }
                LinearReadEvent::Record { data, opcode } => {
                    match mcap::parse_record(opcode, data).expect("parses") {
                        mcap::records::Record::Channel(c) => {
                            channels.insert(c.id, c.topic);
                        }
                        mcap::records::Record::Message { header, data } => out.push((
                            channels[&header.channel_id].clone(),
                            header.sequence,
                            header.log_time,
                            header.publish_time,
                            data.into_owned(),
                        )),
                        _ => {}
                    }
                }
            }
        }
        out
    }

    fn messages(n: usize, topics: usize) -> Vec<Msg> {
        (0..n)
            .map(|i| {
                let payload = format!("{{\"i\":{i},\"pad\":\"{}\"}}", "x".repeat(i % 97));
                (i % topics, 1_000 + 10 * i as u64, payload.into_bytes())
            })
            .collect()
    }

    #[test]
    fn every_reader_finds_every_message_metadata_record_and_chunk() {
        let msgs = messages(2_000, 3);
        let bytes = write(3, &msgs, 4 * 1024, 150, 777, IndexSpill::Memory(Vec::new()));

        let linear = read_linear(&bytes);
        assert_eq!(linear.len(), msgs.len());
        for (i, ((c, t, data), got)) in msgs.iter().zip(&linear).enumerate() {
            assert_eq!(got, &(format!("/t{c}"), i as u32, *t, t + 1, data.clone()));
        }

        // mcap's own strict stream reader agrees.
        let streamed: Vec<_> = mcap::MessageStream::new(&bytes)
            .unwrap()
            .map(|m| m.unwrap().data.into_owned())
            .collect();
        assert_eq!(streamed.len(), msgs.len());

        let summary = mcap::Summary::read(&bytes).unwrap().expect("a summary");
        let stats = summary.stats.as_ref().unwrap();
        assert_eq!(stats.message_count, msgs.len() as u64);
        assert_eq!(stats.channel_count, 3);
        assert_eq!(stats.schema_count, 3);
        assert_eq!(stats.metadata_count, 2);
        assert_eq!(stats.message_start_time, 1_000);
        assert_eq!(stats.message_end_time, 1_000 + 10 * 1_999);
        assert_eq!(stats.channel_message_counts.values().sum::<u64>(), 2_000);
        assert_eq!(stats.chunk_count as usize, summary.chunk_indexes.len());
        // Chunks close at a flush, at the metadata record and at 4 KiB: more than the
        // 14 flushes alone would give.
        assert!(
            summary.chunk_indexes.len() > 14,
            "{}",
            summary.chunk_indexes.len()
        );

        // Each chunk index points at its chunk: reading the chunks one by one through the
        // index gives every message once, in order, within the index's time bounds.
        let mut via_index = Vec::new();
        for index in &summary.chunk_indexes {
            assert_eq!(index.compression, "zstd");
            for m in summary.stream_chunk(&bytes, index).unwrap() {
                let m = m.unwrap();
                assert!((index.message_start_time..=index.message_end_time).contains(&m.log_time));
                via_index.push(m.sequence);
            }
        }
        assert_eq!(via_index, (0..2_000).collect::<Vec<u32>>());

        let names: Vec<String> = summary
            .metadata_indexes
            .iter()
            .map(|i| mcap::read::metadata(&bytes, i).unwrap().name)
            .collect();
        assert_eq!(names, ["first", "middle"]);
        let first = mcap::read::metadata(&bytes, &summary.metadata_indexes[0]).unwrap();
        assert_eq!(first.metadata, BTreeMap::from([("k".into(), "v".into())]));
    }

    #[test]
    fn the_spill_file_gives_the_same_bytes_and_leaves_nothing_behind() {
        let dir = std::env::temp_dir().join(format!("pumpbench-spill-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let spill = IndexSpill::beside(&dir.join("run.mcap"));
        assert!(matches!(spill, IndexSpill::File(_)));
        // Unlinked at once: the directory is empty while the spill is in use.
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 0);
        let msgs = messages(3_000, 2);
        let from_file = write(2, &msgs, 2 * 1024, 40, 10, spill);
        let from_memory = write(2, &msgs, 2 * 1024, 40, 10, IndexSpill::Memory(Vec::new()));
        assert_eq!(from_file, from_memory);
        let summary = mcap::Summary::read(&from_file).unwrap().unwrap();
        assert!(summary.chunk_indexes.len() > 1_000 / 40);
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 0);
        std::fs::remove_dir(&dir).unwrap();
    }

    #[test]
    fn a_missing_directory_keeps_the_index_in_memory() {
        let path = std::env::temp_dir()
            .join(format!("pumpbench-no-such-dir-{}", std::process::id()))
            .join("run.mcap");
        assert!(matches!(IndexSpill::beside(&path), IndexSpill::Memory(_)));
    }

    #[test]
    fn a_file_without_messages_is_valid() {
        let bytes = write(2, &[], 1024, 0, 0, IndexSpill::Memory(Vec::new()));
        assert!(read_linear(&bytes).is_empty());
        let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
        assert!(summary.chunk_indexes.is_empty());
        assert_eq!(summary.channels.len(), 2);
        assert_eq!(summary.stats.unwrap().message_count, 0);
    }

    /// Accepts `budget` bytes, then fails every write.
    struct Failing {
        budget: usize,
    }
    impl Write for Failing {
        fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
            if buf.len() > self.budget {
                return Err(io::Error::other("disk full"));
            }
            self.budget -= buf.len();
            Ok(buf.len())
        }
        fn flush(&mut self) -> io::Result<()> {
            Ok(())
        }
    }

    #[test]
    fn a_failed_write_is_reported_once_and_then_refuses_everything() {
        let mut w = McapFile::new(
            Failing { budget: 100 }, // the header, schema and channel fit; a chunk does not
            "t",
            1024,
            0,
            0,
            IndexSpill::Memory(Vec::new()),
        )
        .unwrap();
        let s = w.add_schema("S", "jsonschema", b"{}").unwrap();
        let c = w.add_channel(s, "/t", "json").unwrap();
        w.write_message(c, 0, 1, 1, b"x").unwrap(); // buffered in the chunk
        assert!(matches!(w.flush(), Err(McapError::Io(_))));
        assert!(matches!(
            w.write_message(c, 1, 2, 2, b"y"),
            Err(McapError::AttemptedWriteAfterFailure)
        ));
        assert!(matches!(
            w.write_metadata("m", &BTreeMap::new()),
            Err(McapError::AttemptedWriteAfterFailure)
        ));
        assert!(matches!(
            w.finish(),
            Err(McapError::AttemptedWriteAfterFailure)
        ));
    }

    #[test]
    fn an_unknown_channel_is_an_error() {
        let mut w =
            McapFile::new(Vec::new(), "t", 1024, 0, 0, IndexSpill::Memory(Vec::new())).unwrap();
        assert!(matches!(
            w.write_message(3, 0, 0, 0, b""),
            Err(McapError::UnknownChannel(0, 3))
        ));
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]

        /// Any messages, chunk size and flush pattern read back as written, through the
        /// linear reader (all CRCs checked) and through the chunk indexes.
        #[test]
        fn any_messages_read_back_as_written(
            msgs in proptest::collection::vec(
                (0usize..4, 0u64..1_000_000, proptest::collection::vec(any::<u8>(), 0..600)),
                0..300,
            ),
            chunk_size_bytes in 1024u64..20_000,
            flush_every in 0usize..50,
            meta_at in 0usize..300,
        ) {
            let bytes = write(4, &msgs, chunk_size_bytes, flush_every, meta_at,
                IndexSpill::Memory(Vec::new()));
            let linear = read_linear(&bytes);
            prop_assert_eq!(linear.len(), msgs.len());
            for (i, ((c, t, data), got)) in msgs.iter().zip(&linear).enumerate() {
                prop_assert_eq!(got, &(format!("/t{c}"), i as u32, *t, t + 1, data.clone()));
            }
            let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
            let mut n = 0;
            for index in &summary.chunk_indexes {
                for m in summary.stream_chunk(&bytes, index).unwrap() {
                    let m = m.unwrap();
                    prop_assert_eq!(m.sequence, n);
                    n += 1;
                }
            }
            prop_assert_eq!(n as usize, msgs.len());
            let lo = msgs.iter().map(|m| m.1).min().unwrap_or(0);
            let hi = msgs.iter().map(|m| m.1).max().unwrap_or(0);
            let stats = summary.stats.unwrap();
            prop_assert_eq!((stats.message_start_time, stats.message_end_time), (lo, hi));
        }
    }
}
