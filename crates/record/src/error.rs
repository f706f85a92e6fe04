//! Errors of the recorder ([`RecordError`]) and of the reader ([`ReadError`]).

use std::{io, path::PathBuf, sync::Arc};

use pumpbench_host_core::topics::Topic;

/// Why a recording could not be created, or a message not recorded.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RecordError {
    /// The directory the recording should go into does not exist.
    #[error("recording directory {} does not exist (enable create_dirs to create it)", dir.display())]
    MissingDirectory {
        /// The missing directory.
        dir: PathBuf,
    },
    /// The parent directory could not be created.
    #[error("cannot create recording directory {}", dir.display())]
    CreateDirectory {
        /// The directory.
        dir: PathBuf,
        /// What the OS said.
        #[source]
        source: io::Error,
    },
    /// The path names an existing file (or directory) and overwriting was not asked for.
    #[error("recording file {} already exists (enable overwrite to replace it)", path.display())]
    AlreadyExists {
        /// The existing path.
        path: PathBuf,
    },
    /// The path has no file name (it is empty, `..` or ends in a separator).
    #[error("recording path {} does not name a file", path.display())]
    NotAFile {
        /// The path given.
        path: PathBuf,
    },
    /// The file could not be opened for writing (permissions, read-only file system, …).
    #[error("cannot open recording file {} for writing", path.display())]
    Open {
        /// The file.
        path: PathBuf,
        /// What the OS said.
        #[source]
        source: io::Error,
    },
    /// Writing the MCAP file failed (for example the disk is full). The writer has stopped;
    /// everything flushed before the failure is still in the file.
    #[error("writing recording {} failed after {bytes_written} bytes", path.display())]
    Write {
        /// The file.
        path: PathBuf,
        /// Bytes handed to the OS before the failure.
        bytes_written: u64,
        /// The first error.
        #[source]
        source: Arc<mcap::McapError>,
    },
    /// An option is out of range.
    #[error("recorder option {name} = {value} is invalid: {reason}")]
    InvalidOption {
        /// Option name.
        name: &'static str,
        /// The value given, formatted.
        value: String,
        /// What is allowed.
        reason: &'static str,
    },
    /// The queue to the writer thread is full; the message was dropped and counted.
    #[error("recording queue full: {topic} message dropped ({dropped_on_topic} dropped on this topic so far)")]
    QueueFull {
        /// Topic of the dropped message.
        topic: Topic,
        /// Messages dropped on this topic so far, this one included.
        dropped_on_topic: u64,
    },
    /// The blocking send did not find queue space in time; the message was dropped and counted.
    #[error("recording queue stayed full for {timeout_ms} ms: {topic} message dropped")]
    Timeout {
        /// Topic of the dropped message.
        topic: Topic,
        /// How long it waited, ms.
        timeout_ms: u64,
    },
    /// The writer thread has stopped (closed or failed); the message was dropped and counted.
    #[error("recorder for {} has stopped; {topic} message dropped", path.display())]
    Stopped {
        /// The file.
        path: PathBuf,
        /// Topic of the dropped message.
        topic: Topic,
    },
    /// A message could not be encoded as JSON.
    #[error("cannot encode {topic} message as JSON")]
    Encode {
        /// Topic of the message.
        topic: Topic,
        /// What serde_json said.
        #[source]
        source: serde_json::Error,
    },
    /// The writer thread panicked; the file is probably not finished.
    #[error("the writer thread for {} panicked", path.display())]
    WriterPanicked {
        /// The file.
        path: PathBuf,
    },
}

impl RecordError {
    /// The I/O error kind behind this error, if any (e.g. `StorageFull` for a full disk).
    pub fn io_kind(&self) -> Option<io::ErrorKind> {
        match self {
            RecordError::CreateDirectory { source, .. } | RecordError::Open { source, .. } => {
                Some(source.kind())
            }
            RecordError::Write { source, .. } => match source.as_ref() {
                mcap::McapError::Io(e) => Some(e.kind()),
                _ => None,
            },
            _ => None,
        }
    }
}

/// Why a recording could not be read.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ReadError {
    /// The file could not be read.
    #[error("cannot read recording {}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// What the OS said.
        #[source]
        source: io::Error,
    },
    /// The file is not a valid (complete) MCAP file.
    #[error("recording {} is not a valid MCAP file", path.display())]
    Mcap {
        /// The file.
        path: PathBuf,
        /// What the MCAP reader said.
        #[source]
        source: mcap::McapError,
    },
    /// Reading the file would exceed the read's memory budget.
    #[error("recording {}: {source}", path.display())]
    Limit {
        /// The file.
        path: PathBuf,
        /// Which limit.
        source: crate::salvage::LimitError,
    },
    /// The file has no summary section (it was not finished; use the streaming reader).
    #[error("recording {} has no summary section (not finished?)", path.display())]
    NoSummary {
        /// The file.
        path: PathBuf,
    },
    /// Files given as one run that are not every part of one split recording.
    #[error("{}: {reason}", path.display())]
    NotOneRun {
        /// The file.
        path: PathBuf,
        /// What is wrong, naming the parts.
        reason: String,
    },
    /// A message did not decode as the type of its topic.
    #[error("message {sequence} on {topic} in {} does not decode", path.display())]
    Decode {
        /// The file.
        path: PathBuf,
        /// The MCAP topic.
        topic: String,
        /// The message's sequence number.
        sequence: u32,
        /// What serde_json said.
        #[source]
        source: serde_json::Error,
    },
}
