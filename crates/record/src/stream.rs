//! A recording read as a stream: the messages of one file, or of the parts of a split
//! set, in log-time order, one chunk at a time, in memory that does not grow with the
//! recording.
//!
//! ```text
//!  part 0 ─ Walker (salvage) ─ held chunk(s) ─┐
//!  part 1 ─ Walker (salvage) ─ held chunk(s) ─┼─ k-way merge by (log time, part) ─▶ messages
//!  part n ─ closed: its first message only ───┘  (opened when that message is due)
//! ```
//!
//! Each file is walked by the salvaging [`Walker`] (damaged and unfinished files, their
//! [`Damage`], every size checked against [`ReadLimits`]), which holds one chunk at a time
//! and reads the file through a window of about a megabyte. A file's messages are put in
//! log-time order by holding them back until no later chunk can hold an earlier message:
//! when the summary is intact, its chunk indexes give every chunk's time range (the
//! earliest start of the chunks not yet read is the horizon); without them (an unfinished
//! file, walked linearly), the start of the last chunk read is (the recorder writes its
//! chunks in time order). At most [`ReadLimits::max_reorder_bytes`] of payload are held;
//! a file whose chunks overlap more than that goes out in file order from there, with a
//! problem noted in its damage. The parts' streams are merged by log time (ties: the
//! earlier part, then file order). A part's file is open only while the merge takes its
//! messages: each is read up to its first message at the open and closed, opened again
//! when that message is due and closed at its end, so a set's memory and open files do not
//! grow with its number of parts ([`RunStream::open_parts`]).
//! [`RunStream::open_in_file_order`] gives the messages as the run recorded them instead
//! (each file in file order, the parts in turn): the order a replay feeds its core for a
//! recording of format 2 or older, whose log times do not give it (from format 3 the
//! core's inputs are logged in that order,
//! [`crate::writer::log_time_after`]).
//!
//! A set is checked before anything is read from it: every part's `split` record, the same
//! run (`first_file` and `run_config.start_time_unix_ns`), no part twice, none missing from
//! part 0 to the last given, and the last given is the run's last (it has no `split_next`
//! record). What is wrong is said by name.

use std::{
    cmp::Reverse,
    collections::{BTreeMap, BinaryHeap},
    path::{Path, PathBuf},
};

use crate::{
    error::ReadError,
    reader::{ChannelInfo, RecordedMessage},
    salvage::{Damage, Item, RawMessage, ReadLimits, Walker},
    Nanos, METADATA_RUN_CONFIG, METADATA_SPLIT, METADATA_SPLIT_NEXT,
};

/// Metadata records by name.
pub type Metadata = BTreeMap<String, BTreeMap<String, String>>;

/// A message held back for time order.
struct Held {
    t: u64,
    ordinal: u64,
    msg: RawMessage,
}

impl PartialEq for Held {
    fn eq(&self, o: &Self) -> bool {
        (self.t, self.ordinal) == (o.t, o.ordinal)
    }
}
impl Eq for Held {}
impl PartialOrd for Held {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Held {
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        (self.t, self.ordinal).cmp(&(o.t, o.ordinal))
    }
}

/// One file's messages in log-time order (see the module docs).
pub struct FileStream {
    path: PathBuf,
    walker: Walker<'static>,
    limits: ReadLimits,
    held: BinaryHeap<Reverse<Held>>,
    held_bytes: u64,
    ordinal: u64,
    metadata: Metadata,
    unknown: u64,
    overflowed: bool,
    yielded: u64,
    damage: Option<Damage>,
    /// Log-time order (else file order: every message as soon as it is read).
    by_time: bool,
}

impl FileStream {
    /// Opens `path` (its summary, when intact, is read now).
    pub fn open(path: &Path, limits: &ReadLimits) -> Result<FileStream, ReadError> {
        let walker = Walker::open(path, *limits)?;
        Ok(FileStream::with_walker(path, walker, limits))
    }

    /// A stream over a recording in memory (`name` for its errors).
    pub fn from_bytes(name: &Path, bytes: Vec<u8>, limits: &ReadLimits) -> FileStream {
        FileStream::with_walker(name, Walker::from_source(Box::new(bytes), *limits), limits)
    }

    fn with_walker(path: &Path, walker: Walker<'static>, limits: &ReadLimits) -> FileStream {
        FileStream {
            path: path.to_path_buf(),
            walker,
            limits: *limits,
            held: BinaryHeap::new(),
            held_bytes: 0,
            ordinal: 0,
            metadata: Metadata::new(),
            unknown: 0,
            overflowed: false,
            yielded: 0,
            damage: None,
            by_time: true,
        }
    }

    /// Messages in file order instead (as the run recorded them: the order its core
    /// processed them in), each as soon as its chunk is read.
    pub fn in_file_order(mut self) -> FileStream {
        self.by_time = false;
        self
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Metadata records met so far (those before the first message once a message has
    /// been read; all of them at the end).
    pub fn metadata(&self) -> &Metadata {
        &self.metadata
    }

    /// The names of the metadata records the file's summary lists (none without one).
    pub fn summary_metadata_names(&self) -> &[String] {
        self.walker.summary_metadata_names()
    }

    /// The channels defined so far, sorted by topic.
    pub fn channels(&self) -> Vec<ChannelInfo> {
        self.walker.channels()
    }

    /// Whether the chunks' time ranges overlapped by more than
    /// [`ReadLimits::max_reorder_bytes`], so that messages went out in file order from there.
    pub fn reorder_budget_spent(&self) -> bool {
        self.overflowed
    }

    /// Messages yielded so far.
    pub fn yielded(&self) -> u64 {
        self.yielded
    }

    /// What was wrong with the file: complete once [`Self::next_message`] has returned
    /// `None`.
    pub fn damage(&self) -> Damage {
        match &self.damage {
            Some(d) => d.clone(),
            None => self.walker.damage().clone(),
        }
    }

    fn limit(&self, source: crate::salvage::LimitError) -> ReadError {
        ReadError::Limit {
            path: self.path.clone(),
            source,
        }
    }

    /// The next message in log-time order, `None` at the end.
    pub fn next_message(&mut self) -> Result<Option<RecordedMessage>, ReadError> {
        loop {
            if self.walker.between_chunks() {
                let horizon = self.walker.horizon();
                if let Some(Reverse(top)) = self.held.peek() {
                    let over = self.held_bytes > self.limits.max_reorder_bytes;
                    if top.t <= horizon || over || !self.by_time {
                        if over && top.t > horizon && !self.overflowed {
                            self.overflowed = true;
                            self.walker.note_problem(format!(
                                "the chunks' time ranges overlap by more than {} bytes of messages: the rest is in file order",
                                self.limits.max_reorder_bytes
                            ));
                        }
                        let Some(Reverse(h)) = self.held.pop() else {
                            continue;
                        };
                        self.held_bytes -= h.msg.data.len() as u64;
                        match self.walker.resolve(h.msg) {
                            Some(m) => {
                                self.yielded += 1;
                                return Ok(Some(m));
                            }
                            None => {
                                self.unknown += 1;
                                continue;
                            }
                        }
                    }
                } else if self.walker.is_done() {
                    if self.damage.is_none() {
                        let mut d = self.walker.finish_ref();
                        if self.unknown > 0 {
                            d.messages_skipped += self.unknown;
                            d.note(format!(
                                "{} messages on a channel the file does not define",
                                self.unknown
                            ));
                        }
                        self.damage = Some(d);
                    }
                    return Ok(None);
                }
            }
            match self.walker.next_item().map_err(|e| self.limit(e))? {
                None => {}
                Some(Item::Metadata(name, map)) => {
                    self.metadata.insert(name, map);
                }
                Some(Item::Message(m)) => {
                    self.held_bytes += m.data.len() as u64;
                    self.ordinal += 1;
                    self.held.push(Reverse(Held {
                        t: if self.by_time { m.log_time } else { 0 },
                        ordinal: self.ordinal,
                        msg: m,
                    }));
                }
            }
        }
    }
}

/// A part of a set: the message it holds next, and its stream while the merge needs it.
///
/// A part is read once at the open (its metadata and first message, for the set's checks
/// and the merge) and closed again; it is opened anew when its first message is due (the
/// first message read again and skipped), and closed at its end. So only the parts whose
/// time ranges overlap are open at once, whatever the number of parts.
struct Part {
    path: PathBuf,
    /// The open stream (None: closed until its first message is due, or ended).
    stream: Option<FileStream>,
    head: Option<RecordedMessage>,
    /// Closed after its first message (`head`) was read: reopened when that is taken.
    dormant: bool,
    /// Index in the set (`split.index`), `None` for a plain file.
    index: Option<u32>,
    /// What the stream knew when it was closed.
    closed: Closed,
}

/// What a closed part's stream knew: its metadata, channels, damage and count.
#[derive(Default)]
struct Closed {
    metadata: Metadata,
    summary_names: Vec<String>,
    channels: Vec<ChannelInfo>,
    damage: Damage,
    yielded: u64,
}

impl Part {
    fn open(path: &Path, limits: &ReadLimits, by_time: bool) -> Result<FileStream, ReadError> {
        let s = FileStream::open(path, limits)?;
        Ok(if by_time { s } else { s.in_file_order() })
    }

    /// Opens `path`, reads its first message, and closes it again.
    fn peek(path: &Path, limits: &ReadLimits, by_time: bool) -> Result<Part, ReadError> {
        let mut stream = Part::open(path, limits, by_time)?;
        let head = stream.next_message()?;
        let mut p = Part {
            path: path.to_path_buf(),
            index: part_index(stream.metadata()),
            dormant: head.is_some(),
            head,
            stream: Some(stream),
            closed: Closed::default(),
        };
        p.close();
        Ok(p)
    }

    fn close(&mut self) {
        if let Some(s) = self.stream.take() {
            self.closed = Closed {
                metadata: s.metadata,
                summary_names: s.walker.summary_metadata_names().to_vec(),
                channels: s.walker.channels(),
                damage: match s.damage {
                    Some(d) => d,
                    None => s.walker.damage().clone(),
                },
                yielded: s.yielded,
            };
        }
    }

    /// Takes the head and reads the one after it (reopening a dormant part; closing the
    /// part at its end).
    fn advance(
        &mut self,
        limits: &ReadLimits,
        by_time: bool,
    ) -> Result<Option<RecordedMessage>, ReadError> {
        let out = self.head.take();
        if self.dormant {
            let mut s = Part::open(&self.path, limits, by_time)?;
            // The first message again: the head just taken.
            s.next_message()?;
            self.stream = Some(s);
            self.dormant = false;
        }
        self.head = match self.stream.as_mut() {
            Some(s) => s.next_message()?,
            None => None,
        };
        if self.head.is_none() {
            self.close();
        }
        Ok(out)
    }

    fn path(&self) -> &Path {
        &self.path
    }

    fn metadata(&self) -> &Metadata {
        self.stream
            .as_ref()
            .map_or(&self.closed.metadata, |s| s.metadata())
    }

    fn summary_metadata_names(&self) -> &[String] {
        self.stream
            .as_ref()
            .map_or(&self.closed.summary_names, |s| s.summary_metadata_names())
    }

    fn channels(&self) -> Vec<ChannelInfo> {
        self.stream
            .as_ref()
            .map_or_else(|| self.closed.channels.clone(), |s| s.channels())
    }

    fn damage(&self) -> Damage {
        self.stream
            .as_ref()
            .map_or_else(|| self.closed.damage.clone(), |s| s.damage())
    }

    fn yielded(&self) -> u64 {
        self.stream
            .as_ref()
            .map_or(self.closed.yielded, |s| s.yielded())
    }
}

/// One run's messages in log-time order: one file, or every part of a split set
/// (see the module docs).
pub struct RunStream {
    parts: Vec<Part>,
    heap: BinaryHeap<Reverse<(u64, usize)>>,
    metadata: Metadata,
    limits: ReadLimits,
    by_time: bool,
}

/// The index of a split recording's part (`split` metadata), `None` for a plain file.
pub fn part_index(meta: &Metadata) -> Option<u32> {
    meta.get(METADATA_SPLIT)?.get("index")?.parse().ok()
}

fn start_of(meta: &Metadata) -> Option<String> {
    meta.get(METADATA_RUN_CONFIG)?
        .get("start_time_unix_ns")
        .cloned()
}

fn first_file_of(meta: &Metadata) -> Option<String> {
    meta.get(METADATA_SPLIT)?.get("first_file").cloned()
}

/// The file name of part `index` of the set whose part 0 is `first_file`
/// (`run-0000.mcap` → `run-0007.mcap`).
pub fn part_name(first_file: &str, index: u32) -> String {
    let (stem, ext) = match first_file.rsplit_once('.') {
        Some((s, e)) => (s, format!(".{e}")),
        None => (first_file, String::new()),
    };
    let stem = stem.strip_suffix("-0000").unwrap_or(stem);
    format!("{stem}-{index:04}{ext}")
}

fn set_error(path: &Path, reason: String) -> ReadError {
    ReadError::NotOneRun {
        path: path.to_path_buf(),
        reason,
    }
}

/// The metadata of `path` before its first message (the `run_config` and `split`
/// records), reading at most its first chunk.
pub fn peek_metadata(path: &Path, limits: &ReadLimits) -> Result<Metadata, ReadError> {
    let mut s = FileStream::open(path, limits)?;
    s.next_message()?;
    Ok(s.metadata)
}

impl RunStream {
    /// Opens one run: one file, or every part of one split recording in any order; the
    /// set is checked (see the module docs) and every part's first chunk is read.
    pub fn open(paths: &[PathBuf], limits: &ReadLimits) -> Result<RunStream, ReadError> {
        RunStream::open_with(paths, limits, true)
    }

    /// As [`Self::open`], the messages in the order the run recorded them: each file in
    /// file order, the parts one after the other. This is the order the run's core
    /// processed its inputs in (the recorder writes them as they are emitted). In a
    /// recording of format 2 or older a log time is the run time an event is about, which
    /// can be earlier than inputs written before it (a balance reading), so a replay of
    /// such a file keeps file order to reproduce the run
    /// ([`crate::inputs::feeds_in_file_order`]).
    pub fn open_in_file_order(
        paths: &[PathBuf],
        limits: &ReadLimits,
    ) -> Result<RunStream, ReadError> {
        RunStream::open_with(paths, limits, false)
    }

    fn open_with(
        paths: &[PathBuf],
        limits: &ReadLimits,
        by_time: bool,
    ) -> Result<RunStream, ReadError> {
        if paths.is_empty() {
            return Err(set_error(Path::new(""), "no recording given".into()));
        }
        let mut parts = Vec::with_capacity(paths.len());
        for p in paths {
            parts.push(Part::peek(p, limits, by_time)?);
        }
        if parts.len() > 1 || parts[0].index.is_some() {
            check_set(&mut parts)?;
        }
        let metadata = parts[0].metadata().clone();
        let mut heap = BinaryHeap::new();
        for (k, p) in parts.iter().enumerate() {
            if let Some(m) = &p.head {
                heap.push(Reverse((if by_time { m.log_time.0 } else { k as u64 }, k)));
            }
        }
        Ok(RunStream {
            parts,
            heap,
            metadata,
            limits: *limits,
            by_time,
        })
    }

    /// The files, in part order.
    pub fn paths(&self) -> Vec<PathBuf> {
        self.parts.iter().map(|p| p.path().to_path_buf()).collect()
    }

    /// Part 0's metadata records before its first message (`run_config`, `split`, …).
    pub fn metadata(&self) -> &Metadata {
        &self.metadata
    }

    /// The channels of every part, sorted by topic (one entry per topic).
    pub fn channels(&self) -> Vec<ChannelInfo> {
        let mut out: BTreeMap<String, ChannelInfo> = BTreeMap::new();
        for p in &self.parts {
            for c in p.channels() {
                out.entry(c.topic.clone()).or_insert(c);
            }
        }
        out.into_values().collect()
    }

    /// The next message of the run in log-time order, `None` at the end.
    pub fn next_message(&mut self) -> Result<Option<RecordedMessage>, ReadError> {
        let Some(Reverse((_, k))) = self.heap.pop() else {
            return Ok(None);
        };
        let part = &mut self.parts[k];
        let out = part.advance(&self.limits, self.by_time)?;
        match &part.head {
            Some(m) => {
                let key = if self.by_time { m.log_time.0 } else { k as u64 };
                self.heap.push(Reverse((key, k)))
            }
            None => self.check_last(k)?,
        }
        Ok(out)
    }

    /// At the end of part `k`: a last part that says the run goes on (found only now
    /// when its summary was lost) is refused.
    fn check_last(&self, k: usize) -> Result<(), ReadError> {
        if k + 1 != self.parts.len() || self.parts[k].index.is_none() {
            return Ok(());
        }
        let s = &self.parts[k];
        match s.metadata().get(METADATA_SPLIT_NEXT) {
            Some(next) => Err(missing_last(s.path(), s.index, next)),
            None => Ok(()),
        }
    }

    /// What was wrong with each part, in part order: (file, damage, messages read) of the
    /// parts that were not intact. Complete at the end of the stream.
    pub fn damaged_parts(&self) -> Vec<(PathBuf, Damage, u64)> {
        self.parts
            .iter()
            .map(|p| (p.path().to_path_buf(), p.damage(), p.yielded()))
            .filter(|(_, d, _)| !d.is_intact())
            .collect()
    }

    /// The damage of every part together (the problems prefixed with the part's name
    /// in a set); intact when every part is.
    pub fn damage(&self) -> Damage {
        let set = self.parts.len() > 1;
        let mut all = Damage {
            finished: true,
            used_index: true,
            ..Damage::default()
        };
        for p in &self.parts {
            let d = p.damage();
            let name = p
                .path()
                .file_name()
                .map_or(String::new(), |n| n.to_string_lossy().into_owned());
            let tag = |s: &str| {
                if set {
                    format!("{name}: {s}")
                } else {
                    s.to_string()
                }
            };
            all.used_index &= d.used_index;
            all.finished &= d.finished;
            all.chunks_skipped += d.chunks_skipped;
            all.messages_skipped += d.messages_skipped;
            all.bytes_skipped += d.bytes_skipped;
            all.lost.extend(d.lost.iter().copied());
            if all.truncated.is_none() {
                all.truncated = d.truncated.as_deref().map(tag);
            }
            for pr in &d.problems {
                all.note(tag(pr));
            }
        }
        all
    }

    /// Metadata of every part, in part order (complete at the end of the stream).
    pub fn part_metadata(&self) -> Vec<&Metadata> {
        self.parts.iter().map(|p| p.metadata()).collect()
    }

    /// How far the read has got: (parts read to their end, parts), for progress.
    pub fn parts_read(&self) -> (usize, usize) {
        let done = self
            .parts
            .iter()
            .filter(|p| !p.dormant && p.stream.is_none())
            .count();
        (done, self.parts.len())
    }

    /// How many parts' files are open now (those whose messages the merge is taking; at
    /// most the parts whose time ranges overlap), for the memory it bounds.
    pub fn open_parts(&self) -> usize {
        self.parts.iter().filter(|p| p.stream.is_some()).count()
    }
}

fn missing_last(path: &Path, index: Option<u32>, next: &BTreeMap<String, String>) -> ReadError {
    let next_file = next.get("next_file").cloned().unwrap_or_default();
    let next_index = next
        .get("index")
        .cloned()
        .or_else(|| index.map(|i| (i + 1).to_string()))
        .unwrap_or_default();
    set_error(
        path,
        format!(
            "is part {} of its split recording and the run goes on: part {next_index} is missing ({next_file}); give every part of the run",
            index.map_or(String::new(), |i| i.to_string())
        ),
    )
}

/// Checks that `parts` are every part of one split run; sorts them by index.
fn check_set(parts: &mut [Part]) -> Result<(), ReadError> {
    for p in parts.iter() {
        if p.index.is_none() {
            return Err(set_error(
                p.path(),
                format!(
                    "not a part of a split recording (no `{METADATA_SPLIT}` metadata); give one plain recording, or every part of one split run"
                ),
            ));
        }
    }
    parts.sort_by_key(|p| p.index);
    let key = |p: &Part| (first_file_of(p.metadata()), start_of(p.metadata()));
    let k0 = key(&parts[0]);
    for p in parts.iter() {
        let k = key(p);
        if k != k0 {
            return Err(set_error(
                p.path(),
                format!(
                    "belongs to another run than {}: its first part is {} and it started at {} ns (run_config.start_time_unix_ns), against {} and {}",
                    parts[0].path().display(),
                    k.0.as_deref().unwrap_or("?"),
                    k.1.as_deref().unwrap_or("?"),
                    k0.0.as_deref().unwrap_or("?"),
                    k0.1.as_deref().unwrap_or("?"),
                ),
            ));
        }
    }
    for w in parts.windows(2) {
        if w[0].index == w[1].index {
            return Err(set_error(
                w[1].path(),
                format!(
                    "is part {} of its split recording, and so is {}: a part is given twice",
                    w[1].index.unwrap_or(0),
                    w[0].path().display()
                ),
            ));
        }
    }
    let first_file = k0.0.unwrap_or_default();
    let given: Vec<u32> = parts.iter().filter_map(|p| p.index).collect();
    let last = given.last().copied().unwrap_or(0);
    let missing: Vec<u32> = (0..=last).filter(|i| !given.contains(i)).collect();
    if let Some(&m) = missing.first() {
        let shown: Vec<u32> = missing.iter().take(8).copied().collect();
        let numbers = shown
            .iter()
            .map(|i| i.to_string())
            .collect::<Vec<_>>()
            .join(", ");
        let names = shown
            .iter()
            .map(|&i| part_name(&first_file, i))
            .collect::<Vec<_>>()
            .join(", ");
        let more = if missing.len() > 8 {
            format!(" and {} more", missing.len() - 8)
        } else {
            String::new()
        };
        let what = if missing.len() == 1 {
            format!("part {numbers} is missing ({names})")
        } else {
            format!("parts {numbers}{more} are missing ({names}{more})")
        };
        let at = parts
            .iter()
            .find(|p| p.index > Some(m))
            .unwrap_or(&parts[0]);
        return Err(set_error(
            at.path(),
            format!(
                "is part {} of a split recording; {what} (the parts given: {}); give every part of the run",
                at.index.unwrap_or(0),
                given
                    .iter()
                    .map(|i| i.to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        ));
    }
    let lastp = &parts[parts.len() - 1];
    let s = lastp;
    if s.summary_metadata_names()
        .iter()
        .any(|n| n == METADATA_SPLIT_NEXT)
        || s.metadata().contains_key(METADATA_SPLIT_NEXT)
    {
        let next = s
            .metadata()
            .get(METADATA_SPLIT_NEXT)
            .cloned()
            .unwrap_or_else(|| {
                let mut m = BTreeMap::new();
                m.insert(
                    "next_file".to_string(),
                    part_name(&first_file, lastp.index.unwrap_or(0) + 1),
                );
                m
            });
        return Err(missing_last(s.path(), lastp.index, &next));
    }
    Ok(())
}

/// Every message of `stream`, in order (for tests and small files).
pub fn collect(stream: &mut RunStream) -> Result<Vec<RecordedMessage>, ReadError> {
    let mut out = Vec::new();
    while let Some(m) = stream.next_message()? {
        out.push(m);
    }
    Ok(out)
}

/// The log time of a message as seconds of run time, from `start_unix_ns`.
pub fn run_time_s(t: Nanos, start_unix_ns: u64) -> f64 {
    (t.0 as f64 - start_unix_ns as f64) * 1e-9
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mcap_file::{IndexSpill, McapFile};
    use proptest::prelude::*;

    /// (topic index, log time, payload) of one message.
    type Msg = (usize, u64, Vec<u8>);

    fn dir() -> PathBuf {
        let d = std::env::temp_dir().join(format!(
            "pumpbench-stream-{}-{:?}",
            std::process::id(),
            std::thread::current().id()
        ));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    /// An MCAP file of `msgs` in the order given, chunks closed at `chunk_bytes` and
    /// after every `flush_every` messages, with `meta` records first.
    fn write(msgs: &[Msg], chunk_bytes: u64, flush_every: usize, meta: &Metadata) -> Vec<u8> {
        let mut w = McapFile::new(
            Vec::new(),
            "test",
            chunk_bytes,
            0,
            0,
            IndexSpill::Memory(Vec::new()),
        )
        .unwrap();
        for (name, m) in meta {
            w.write_metadata(name, m).unwrap();
        }
        let ids: Vec<u16> = (0..3)
            .map(|t| {
                let s = w.add_schema(&format!("S{t}"), "jsonschema", b"{}").unwrap();
                w.add_channel(s, &format!("/t{t}"), "json").unwrap()
            })
            .collect();
        for (i, (c, t, data)) in msgs.iter().enumerate() {
            w.write_message(ids[*c], i as u32, *t, *t, data).unwrap();
            if flush_every > 0 && (i + 1) % flush_every == 0 {
                w.flush().unwrap();
            }
        }
        w.finish().unwrap()
    }

    /// Three topics of increasing log times, interleaved as `order` says (each a topic
    /// index), every payload naming its topic and place.
    fn interleave(order: &[usize], steps: &[u64]) -> Vec<Msg> {
        let mut t = [0u64; 3];
        let mut n = [0u32; 3];
        order
            .iter()
            .zip(steps.iter().cycle())
            .map(|(&c, &dt)| {
                t[c] += dt;
                n[c] += 1;
                (c, 1_000 + t[c], format!("{c}:{}", n[c]).into_bytes())
            })
            .collect()
    }

    fn read_all(paths: &[PathBuf]) -> Result<(Vec<RecordedMessage>, Damage), ReadError> {
        let mut s = RunStream::open(paths, &ReadLimits::default())?;
        let m = collect(&mut s)?;
        Ok((m, s.damage()))
    }

    fn key(m: &RecordedMessage) -> (u64, Vec<u8>) {
        (m.log_time.0, m.data.clone())
    }

    fn split_meta(index: u32, start: &str, next: Option<u32>) -> Metadata {
        let mut meta = Metadata::new();
        meta.insert(
            METADATA_RUN_CONFIG.into(),
            BTreeMap::from([("start_time_unix_ns".into(), start.into())]),
        );
        meta.insert(
            METADATA_SPLIT.into(),
            BTreeMap::from([
                ("index".into(), index.to_string()),
                ("first_file".into(), "run-0000.mcap".into()),
            ]),
        );
        if let Some(n) = next {
            meta.insert(
                METADATA_SPLIT_NEXT.into(),
                BTreeMap::from([
                    ("index".into(), n.to_string()),
                    ("next_file".into(), part_name("run-0000.mcap", n)),
                ]),
            );
        }
        meta
    }

    /// Writes `msgs` as a set of `parts` parts (cut at equal counts) into `d`.
    fn write_set(d: &Path, msgs: &[Msg], parts: usize, chunk: u64, flush: usize) -> Vec<PathBuf> {
        let per = msgs.len().div_ceil(parts).max(1);
        let mut out = Vec::new();
        for k in 0..parts {
            let lo = (k * per).min(msgs.len());
            let hi = ((k + 1) * per).min(msgs.len());
            let next = (k + 1 < parts).then_some(k as u32 + 1);
            let bytes = write(
                &msgs[lo..hi],
                chunk,
                flush,
                &split_meta(k as u32, "7", next),
            );
            let p = d.join(part_name("run-0000.mcap", k as u32));
            std::fs::write(&p, bytes).unwrap();
            out.push(p);
        }
        out
    }

    fn sorted_in(msgs: &[Msg]) -> Vec<(u64, Vec<u8>)> {
        let mut v: Vec<(u64, Vec<u8>)> = msgs.iter().map(|m| (m.1, m.2.clone())).collect();
        v.sort();
        v
    }

    #[test]
    fn part_names_follow_the_first_file() {
        assert_eq!(part_name("run-0000.mcap", 7), "run-0007.mcap");
        assert_eq!(part_name("day-0000.mcap", 23), "day-0023.mcap");
    }

    #[test]
    fn a_set_is_refused_by_name_when_a_part_is_missing_twice_or_of_another_run() {
        let d = dir().join("refused");
        std::fs::create_dir_all(&d).unwrap();
        let msgs = interleave(&[0, 1, 2].repeat(200), &[3, 5, 7]);
        let parts = write_set(&d, &msgs, 4, 1024, 17);
        // Whole, in any order: read.
        let mut shuffled = parts.clone();
        shuffled.reverse();
        let (got, damage) = read_all(&shuffled).unwrap();
        assert_eq!(got.len(), msgs.len());
        assert!(damage.is_intact());
        let err = |paths: &[PathBuf]| match read_all(paths) {
            Err(e) => e.to_string(),
            Ok(_) => panic!("accepted {paths:?}"),
        };
        // The first, a middle and the last part missing.
        let e = err(&parts[1..]);
        assert!(e.contains("part 0 is missing (run-0000.mcap)"), "{e}");
        let e = err(&[parts[0].clone(), parts[1].clone(), parts[3].clone()]);
        assert!(e.contains("part 2 is missing (run-0002.mcap)"), "{e}");
        let e = err(&parts[..3]);
        assert!(
            e.contains("run-0002.mcap") && e.contains("part 3 is missing (run-0003.mcap)"),
            "{e}"
        );
        // A part twice (the same file, or a copy).
        let copy = d.join("copy-of-part-1.mcap");
        std::fs::copy(&parts[1], &copy).unwrap();
        let mut twice = parts.clone();
        twice.push(copy);
        let e = err(&twice);
        assert!(e.contains("given twice") && e.contains("part 1"), "{e}");
        // A part of another run (same names, another start time).
        let other = d.join("other");
        std::fs::create_dir_all(&other).unwrap();
        let bytes = write(&msgs[..10], 1024, 0, &split_meta(2, "8", Some(3)));
        std::fs::write(other.join("run-0002.mcap"), bytes).unwrap();
        let mixed = vec![
            parts[0].clone(),
            parts[1].clone(),
            other.join("run-0002.mcap"),
            parts[3].clone(),
        ];
        let e = err(&mixed);
        assert!(
            e.contains("another run") && e.contains("run-0002.mcap"),
            "{e}"
        );
        // A plain file among parts.
        let plain = d.join("plain.mcap");
        std::fs::write(&plain, write(&msgs[..10], 1024, 0, &Metadata::new())).unwrap();
        let e = err(&[parts[0].clone(), plain]);
        assert!(e.contains("plain.mcap") && e.contains("not a part"), "{e}");
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn a_last_part_whose_summary_is_lost_is_still_known_not_to_be_the_last() {
        let d = dir().join("lastcut");
        std::fs::create_dir_all(&d).unwrap();
        let msgs = interleave(&[0, 1].repeat(100), &[3, 5]);
        let parts = write_set(&d, &msgs, 3, 1024, 9);
        // Part 1 loses its summary (cut just before the footer): the `split_next` record,
        // in the data section, is still found.
        let b = std::fs::read(&parts[1]).unwrap();
        std::fs::write(&parts[1], &b[..b.len() - 40]).unwrap();
        let e = read_all(&parts[..2]).expect_err("refused").to_string();
        assert!(e.contains("part 2 is missing (run-0002.mcap)"), "{e}");
        std::fs::remove_dir_all(&d).unwrap();
    }

    /// A set of 12 parts whose neighbours overlap in time: the merge holds at most the
    /// overlapping parts open (two here), none after the open and none at the end, and
    /// gives every message once in time order with each part's count.
    #[test]
    fn only_the_parts_the_merge_is_taking_are_open() {
        let d = dir().join("lazy");
        std::fs::create_dir_all(&d).unwrap();
        // The three topics in step (one period each), so that only neighbours overlap.
        let mut msgs = interleave(&[0, 1, 2].repeat(400), &[5]);
        // Each part's last messages carry later log times than the next part's first ones
        // (a message logged late at a split).
        let per = msgs.len() / 12;
        for k in 1..12 {
            let t_next = msgs[k * per].1;
            for m in &mut msgs[k * per - 3..k * per] {
                m.1 = t_next + 40;
            }
        }
        let mut parts = write_set(&d, &msgs, 12, 1024, 17);
        parts.reverse();
        let mut s = RunStream::open(&parts, &ReadLimits::default()).unwrap();
        assert_eq!(s.open_parts(), 0);
        assert_eq!(s.parts_read(), (0, 12));
        let (mut most, mut got, mut done) = (0, Vec::new(), 0);
        while let Some(m) = s.next_message().unwrap() {
            most = most.max(s.open_parts());
            let (d, n) = s.parts_read();
            assert!(
                d >= done && d <= n,
                "parts read only grow: {done} → {d} of {n}"
            );
            done = d;
            got.push(m);
        }
        assert_eq!(most, 2, "at most the two parts of an overlap are open");
        assert_eq!(s.open_parts(), 0);
        assert_eq!(s.parts_read(), (12, 12));
        assert!(got.windows(2).all(|w| w[0].log_time <= w[1].log_time));
        let mut keys: Vec<_> = got.iter().map(key).collect();
        keys.sort();
        assert_eq!(keys, sorted_in(&msgs));
        assert!(s.damage().is_intact(), "{:?}", s.damage());
        // Each part's metadata, read again at its reopening, is there at the end.
        assert!(s
            .part_metadata()
            .iter()
            .enumerate()
            .all(|(k, m)| part_index(m) == Some(k as u32)));
        std::fs::remove_dir_all(&d).unwrap();
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 40, ..ProptestConfig::default() })]

        /// Any interleaving of three topics, any chunking, one file or a set of parts:
        /// every message comes out once, in log-time order.
        #[test]
        fn messages_out_are_messages_in_in_time_order(
            order in proptest::collection::vec(0usize..3, 0..400),
            steps in proptest::collection::vec(1u64..50, 1..8),
            chunk in 1024u64..6000,
            flush in 0usize..40,
            parts in 1usize..5,
            reverse in any::<bool>(),
        ) {
            let d = dir().join(format!("p{parts}-{chunk}-{flush}-{}", order.len()));
            std::fs::create_dir_all(&d).unwrap();
            let msgs = interleave(&order, &steps);
            let mut paths = if parts == 1 {
                let p = d.join("one.mcap");
                std::fs::write(&p, write(&msgs, chunk, flush, &Metadata::new())).unwrap();
                vec![p]
            } else {
                write_set(&d, &msgs, parts, chunk, flush)
            };
            if reverse {
                paths.reverse();
            }
            let (got, damage) = read_all(&paths).unwrap();
            prop_assert!(damage.is_intact());
            prop_assert!(got.windows(2).all(|w| w[0].log_time <= w[1].log_time));
            let mut keys: Vec<_> = got.iter().map(key).collect();
            keys.sort();
            prop_assert_eq!(keys, sorted_in(&msgs));
            std::fs::remove_dir_all(&d).unwrap();
        }

        /// A damaged file (bytes flipped, cut anywhere) never panics; what comes out was
        /// put in, once; a file only cut comes out in time order.
        #[test]
        fn damaged_files_never_panic_and_give_only_what_was_written(
            order in proptest::collection::vec(0usize..3, 1..300),
            chunk in 1024u64..4000,
            flips in proptest::collection::vec((any::<u32>(), any::<u8>()), 0..6),
            cut in 0.0f64..1.0,
        ) {
            let d = dir().join(format!("dmg-{chunk}-{}-{}", order.len(), flips.len()));
            std::fs::create_dir_all(&d).unwrap();
            // Time order = file order, so that even a walk without the index gives time
            // order (the recorder's files are written so).
            let msgs: Vec<Msg> = order
                .iter()
                .enumerate()
                .map(|(i, &c)| (c, 1_000 + 10 * i as u64, format!("{c}:{i}").into_bytes()))
                .collect();
            let mut bytes = write(&msgs, chunk, 13, &Metadata::new());
            let flipped = !flips.is_empty();
            for (at, x) in flips {
                let n = bytes.len();
                bytes[at as usize % n] ^= x.max(1);
            }
            bytes.truncate(((bytes.len() as f64) * cut) as usize);
            let p = d.join("d.mcap");
            std::fs::write(&p, &bytes).unwrap();
            if let Ok((got, _damage)) = read_all(&[p]) {
                let written = sorted_in(&msgs);
                let mut keys: Vec<_> = got.iter().map(key).collect();
                if !flipped {
                    prop_assert!(got.windows(2).all(|w| w[0].log_time <= w[1].log_time));
                }
                keys.sort();
                keys.dedup();
                prop_assert_eq!(keys.len(), got.len(), "a message came out twice");
                for k in &keys {
                    prop_assert!(written.binary_search(k).is_ok(), "{:?} was never written", k);
                }
            }
            std::fs::remove_dir_all(&d).unwrap();
        }
    }
}
