//! Reading recordings back, for tests and replay.
//!
//! - [`Recording`]: a whole, finished file in memory; strict (any error is an error).
//! - [`StreamingReader`]: a linear pass over any [`Read`] with mcap's `sans_io`
//!   reader that tolerates a truncated file (a killed recording): it yields every
//!   message of every complete, CRC-checked chunk and then reports how the file
//!   ended in [`StreamEnd`].

use std::{
    collections::{BTreeMap, HashMap},
    fs::File,
    io::{BufReader, Read},
    path::{Path, PathBuf},
};

use mcap::{
    records::Record,
    sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions},
};

use crate::error::ReadError;
use pumpbench_host_core::{
    topics::{Topic, TopicMessage},
    Nanos,
};

/// One message as stored.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecordedMessage {
    /// MCAP topic name.
    pub topic: String,
    /// Per-channel sequence number (0, 1, … as written by the recorder).
    pub sequence: u32,
    /// Log time, ns.
    pub log_time: Nanos,
    /// Publish time, ns.
    pub publish_time: Nanos,
    /// The JSON payload.
    pub data: Vec<u8>,
}

impl RecordedMessage {
    /// Our topic, `None` for a foreign topic.
    pub fn topic(&self) -> Option<Topic> {
        Topic::from_name(&self.topic)
    }

    /// Decodes the payload as `M` (whatever the topic; check [`Self::topic`] first).
    pub fn decode<M: TopicMessage>(&self, path: &Path) -> Result<M, ReadError> {
        serde_json::from_slice(&self.data).map_err(|source| ReadError::Decode {
            path: path.to_path_buf(),
            topic: self.topic.clone(),
            sequence: self.sequence,
            source,
        })
    }
}

/// A channel with its schema, as found in a file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChannelInfo {
    /// MCAP topic name.
    pub topic: String,
    /// Message encoding (`"json"` for ours).
    pub message_encoding: String,
    /// Schema name (empty without schema).
    pub schema_name: String,
    /// Schema encoding (`"jsonschema"` for ours; empty without schema).
    pub schema_encoding: String,
    /// Schema bytes.
    pub schema_data: Vec<u8>,
}

/// A finished recording, read into memory.
#[derive(Debug, Clone)]
pub struct Recording {
    path: PathBuf,
    bytes: Vec<u8>,
}

impl Recording {
    /// Reads the file.
    pub fn open(path: impl AsRef<Path>) -> Result<Recording, ReadError> {
        let path = path.as_ref().to_path_buf();
        let bytes = std::fs::read(&path).map_err(|source| ReadError::Io {
            path: path.clone(),
            source,
        })?;
        Ok(Recording { path, bytes })
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn mcap_err(&self, source: mcap::McapError) -> ReadError {
        ReadError::Mcap {
            path: self.path.clone(),
            source,
        }
    }

    /// The summary section (fails for an unfinished file).
    pub fn summary(&self) -> Result<mcap::Summary, ReadError> {
        mcap::Summary::read(&self.bytes)
            .map_err(|e| self.mcap_err(e))?
            .ok_or_else(|| ReadError::NoSummary {
                path: self.path.clone(),
            })
    }

    /// Channels and schemas from the summary, sorted by topic.
    pub fn channels(&self) -> Result<Vec<ChannelInfo>, ReadError> {
        let summary = self.summary()?;
        let mut out: Vec<ChannelInfo> = summary
            .channels
            .values()
            .map(|c| channel_info(c.as_ref()))
            .collect();
        out.sort_by(|a, b| a.topic.cmp(&b.topic));
        Ok(out)
    }

    /// Metadata records by name (a later record of the same name replaces an earlier one).
    pub fn metadata(&self) -> Result<BTreeMap<String, BTreeMap<String, String>>, ReadError> {
        let summary = self.summary()?;
        let mut out = BTreeMap::new();
        for index in &summary.metadata_indexes {
            let m = mcap::read::metadata(&self.bytes, index).map_err(|e| self.mcap_err(e))?;
            out.insert(m.name, m.metadata);
        }
        Ok(out)
    }

    /// Every message in file order; any malformed record is an error.
    pub fn messages(&self) -> Result<Vec<RecordedMessage>, ReadError> {
        let stream = mcap::MessageStream::new(&self.bytes).map_err(|e| self.mcap_err(e))?;
        stream
            .map(|m| {
                let m = m.map_err(|e| self.mcap_err(e))?;
                Ok(RecordedMessage {
                    topic: m.channel.topic.clone(),
                    sequence: m.sequence,
                    log_time: Nanos(m.log_time),
                    publish_time: Nanos(m.publish_time),
                    data: m.data.into_owned(),
                })
            })
            .collect()
    }

    /// The messages of `M`'s topic, decoded, with their log times.
    pub fn decode_topic<M: TopicMessage>(&self) -> Result<Vec<(Nanos, M)>, ReadError> {
        decode_all(&self.messages()?, &self.path)
    }

    /// Messages per topic name.
    pub fn counts(&self) -> Result<BTreeMap<String, u64>, ReadError> {
        Ok(count_topics(&self.messages()?))
    }
}

fn channel_info(c: &mcap::Channel<'_>) -> ChannelInfo {
    ChannelInfo {
        topic: c.topic.clone(),
        message_encoding: c.message_encoding.clone(),
        schema_name: c
            .schema
            .as_ref()
            .map(|s| s.name.clone())
            .unwrap_or_default(),
        schema_encoding: c
            .schema
            .as_ref()
            .map(|s| s.encoding.clone())
            .unwrap_or_default(),
        schema_data: c
            .schema
            .as_ref()
            .map(|s| s.data.to_vec())
            .unwrap_or_default(),
    }
}

/// Decodes the messages of `M`'s topic among `messages`.
pub fn decode_all<M: TopicMessage>(
    messages: &[RecordedMessage],
    path: &Path,
) -> Result<Vec<(Nanos, M)>, ReadError> {
    messages
        .iter()
        .filter(|m| m.topic == M::TOPIC.name())
        .map(|m| Ok((m.log_time, m.decode::<M>(path)?)))
        .collect()
}

/// Messages per topic name.
pub fn count_topics(messages: &[RecordedMessage]) -> BTreeMap<String, u64> {
    let mut counts = BTreeMap::new();
    for m in messages {
        *counts.entry(m.topic.clone()).or_insert(0) += 1;
    }
    counts
}

/// How a streaming read ended.
#[derive(Debug)]
#[non_exhaustive]
pub enum StreamEnd {
    /// The file ended with its footer and end magic.
    Complete,
    /// The file stopped early or a record was damaged; everything before it was read.
    Truncated {
        /// Bytes read from the source before stopping.
        bytes_read: u64,
        /// What the reader met.
        error: mcap::McapError,
    },
    /// Reading the source failed.
    Io {
        /// Bytes read before the failure.
        bytes_read: u64,
        /// What the OS said.
        error: std::io::Error,
    },
}

impl StreamEnd {
    /// True for [`StreamEnd::Complete`].
    pub fn is_complete(&self) -> bool {
        matches!(self, StreamEnd::Complete)
    }
}

/// Largest record (chunk) the streaming reader accepts, bytes.
pub const STREAM_RECORD_LIMIT_BYTES: usize = 256 * 1024 * 1024;
/// Largest single read from the source, bytes.
const STREAM_READ_BYTES: usize = 256 * 1024;

/// Linear, truncation-tolerant reader. Iterate it for messages; afterwards
/// [`Self::end`], [`Self::metadata`] and [`Self::channels`] tell the rest.
pub struct StreamingReader<R: Read> {
    source: R,
    reader: LinearReader,
    schemas: HashMap<u16, (String, String, Vec<u8>)>,
    channels: HashMap<u16, ChannelInfo>,
    metadata: BTreeMap<String, BTreeMap<String, String>>,
    bytes_read: u64,
    end: Option<StreamEnd>,
}

impl StreamingReader<BufReader<File>> {
    /// Opens a file for streaming.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, ReadError> {
        let path = path.as_ref();
        let file = File::open(path).map_err(|source| ReadError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Ok(StreamingReader::new(BufReader::new(file)))
    }
}

impl<R: Read> StreamingReader<R> {
    /// Streams from any reader.
    pub fn new(source: R) -> Self {
        let options = LinearReaderOptions::default()
            .with_prevalidate_chunk_crcs(true)
            .with_record_length_limit(STREAM_RECORD_LIMIT_BYTES);
        StreamingReader {
            source,
            reader: LinearReader::new_with_options(options),
            schemas: HashMap::new(),
            channels: HashMap::new(),
            metadata: BTreeMap::new(),
            bytes_read: 0,
            end: None,
        }
    }

    /// How the stream ended; `None` until the iterator has returned `None`.
    pub fn end(&self) -> Option<&StreamEnd> {
        self.end.as_ref()
    }

    /// Metadata records seen so far, by name.
    pub fn metadata(&self) -> &BTreeMap<String, BTreeMap<String, String>> {
        &self.metadata
    }

    /// Channels seen so far, sorted by topic.
    pub fn channels(&self) -> Vec<ChannelInfo> {
        let mut out: Vec<ChannelInfo> = self.channels.values().cloned().collect();
        out.sort_by(|a, b| a.topic.cmp(&b.topic));
        out
    }

    fn stop_mcap(&mut self, error: mcap::McapError) {
        self.end = Some(StreamEnd::Truncated {
            bytes_read: self.bytes_read,
            error,
        });
    }
}

impl<R: Read> Iterator for StreamingReader<R> {
    type Item = RecordedMessage;

    fn next(&mut self) -> Option<RecordedMessage> {
        if self.end.is_some() {
            return None;
        }
        loop {
            let event = match self.reader.next_event() {
                None => {
                    self.end = Some(StreamEnd::Complete);
                    return None;
                }
                Some(Err(e)) => {
                    self.stop_mcap(e);
                    return None;
                }
                Some(Ok(event)) => event,
            };
            let record = match event {
                LinearReadEvent::ReadRequest(need) => {
                    let want = need.clamp(1, STREAM_READ_BYTES);
                    let buf = self.reader.insert(want);
                    match read_retrying(&mut self.source, buf) {
                        Ok(n) => {
                            self.bytes_read += n as u64;
                            self.reader.notify_read(n);
                            continue;
                        }
                        Err(error) => {
                            self.reader.notify_read(0);
                            self.end = Some(StreamEnd::Io {
                                bytes_read: self.bytes_read,
                                error,
                            });
                            return None;
                        }
                    }
                }
                LinearReadEvent::Record { data, opcode } => {
                    match mcap::parse_record(opcode, data) {
                        Ok(r) => r.into_owned(),
                        Err(e) => {
                            self.stop_mcap(e);
                            return None;
                        }
                    }
                }
            };
            match record {
                Record::Schema { header, data } => {
                    self.schemas
                        .insert(header.id, (header.name, header.encoding, data.into_owned()));
                }
                Record::Channel(c) => {
                    let (schema_name, schema_encoding, schema_data) =
                        self.schemas.get(&c.schema_id).cloned().unwrap_or_default();
                    self.channels.insert(
                        c.id,
                        ChannelInfo {
                            topic: c.topic,
                            message_encoding: c.message_encoding,
                            schema_name,
                            schema_encoding,
                            schema_data,
                        },
                    );
                }
                Record::Metadata(m) => {
                    self.metadata.insert(m.name, m.metadata);
                }
                Record::Message { header, data } => {
                    let Some(channel) = self.channels.get(&header.channel_id) else {
                        self.stop_mcap(mcap::McapError::UnknownChannel(
                            header.sequence,
                            header.channel_id,
                        ));
                        return None;
                    };
                    return Some(RecordedMessage {
                        topic: channel.topic.clone(),
                        sequence: header.sequence,
                        log_time: Nanos(header.log_time),
                        publish_time: Nanos(header.publish_time),
                        data: data.into_owned(),
                    });
                }
                _ => {}
            }
        }
    }
}

fn read_retrying<R: Read>(source: &mut R, buf: &mut [u8]) -> std::io::Result<usize> {
    loop {
        match source.read(buf) {
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            other => return other,
        }
    }
}

/// Everything a streaming pass found.
#[derive(Debug)]
pub struct TolerantRead {
    /// Messages in file order.
    pub messages: Vec<RecordedMessage>,
    /// Metadata records by name.
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    /// Channels, sorted by topic.
    pub channels: Vec<ChannelInfo>,
    /// How the file ended.
    pub end: StreamEnd,
}

/// Reads a possibly truncated file to its last complete chunk.
pub fn read_tolerant(path: impl AsRef<Path>) -> Result<TolerantRead, ReadError> {
    let mut reader = StreamingReader::open(path)?;
    let messages: Vec<RecordedMessage> = reader.by_ref().collect();
    let end = reader.end.take().unwrap_or(StreamEnd::Complete);
    Ok(TolerantRead {
        messages,
        metadata: std::mem::take(&mut reader.metadata),
        channels: reader.channels(),
        end,
    })
}
