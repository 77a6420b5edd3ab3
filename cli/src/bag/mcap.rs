//! MCAP files (ROS 2's default bag storage since Iron) through Foxglove's `mcap` crate: every
//! message in file order, read as a stream (memory bounded by the largest chunk, not the file).
//! Chunks may be uncompressed, lz4 or zstd.
//!
//! The crate's `LinearReader` walks the records (chunks, decompression, CRCs); the three records a
//! bag reader needs (schema, channel, message) are sliced here instead of by `mcap::parse_record`,
//! which reserves whatever a string's length prefix declares: a damaged 5 KB file made it ask for
//! 2.2 GB (found by the `bag_mcap` fuzz target). Every other record is skipped unparsed.

use super::cloud::Encoding;
use super::Message;
use ::mcap::records::op;
use ::mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
use anyhow::{anyhow, Context, Result};
use std::collections::HashMap;
use std::io::{BufReader, Read};
use std::ops::ControlFlow;
use std::path::Path;

/// No record or decompressed chunk of a real recording comes near this; a larger declared length is
/// a damaged file, refused before the reader allocates for it.
const MAX_RECORD_BYTES: usize = 1 << 30;
/// Most a record may hold per byte of the file: a record outside a compressed chunk holds at most
/// the file's bytes, one inside at most what its chunk decompresses to, and lz4 tops out near 255:1.
/// The reader zero-fills a record's declared length before reading it, so without this a damaged
/// 5 KB file made it allocate up to [`MAX_RECORD_BYTES`] (found by the `bag_mcap` fuzz target).
const MAX_BYTES_PER_FILE_BYTE: u64 = 256;

/// The longest record a file of `len` bytes may declare.
fn record_limit(len: u64) -> usize {
    let limit = len.saturating_mul(MAX_BYTES_PER_FILE_BYTE).max(1 << 20);
    usize::try_from(limit).map_or(MAX_RECORD_BYTES, |l| l.min(MAX_RECORD_BYTES))
}

/// Hands every message of the file to `f`, in file order, until `f` breaks. A file cut short is
/// reported after its last whole message.
pub(super) fn visit(
    path: &Path,
    f: &mut dyn FnMut(Message<'_>) -> Result<ControlFlow<()>>,
) -> Result<()> {
    let file =
        std::fs::File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let len = file
        .metadata()
        .with_context(|| format!("cannot read {}", path.display()))?
        .len();
    visit_reader(BufReader::new(file), len, path, f)
}

/// A channel as its record declared it.
struct Channel {
    topic: String,
    encoding: Option<Encoding>,
    schema_id: u16,
}

/// [`visit`] on a stream of the file's `len` bytes (`&[u8]` for a bag in memory); `path` names it.
pub(super) fn visit_reader(
    mut bytes: impl Read,
    len: u64,
    path: &Path,
    f: &mut dyn FnMut(Message<'_>) -> Result<ControlFlow<()>>,
) -> Result<()> {
    let options = LinearReaderOptions::default().with_record_length_limit(record_limit(len));
    let mut reader = LinearReader::new_with_options(options);
    let mut schemas: HashMap<u16, String> = HashMap::new();
    let mut channels: HashMap<u16, Channel> = HashMap::new();
    let mut n = 0usize;
    let damaged = |n: usize, e: &dyn std::fmt::Display| {
        anyhow!(
            "{} is damaged or cut short after {n} messages ({e}); the mcap tool's `mcap recover` \
             salvages the messages of a cut-off recording",
            path.display()
        )
    };
    while let Some(event) = reader.next_event() {
        let need = match event.map_err(|e| damaged(n, &e))? {
            LinearReadEvent::ReadRequest(need) => need,
            LinearReadEvent::Record { opcode, data } => {
                let mut r = Fields(data);
                let bad = |e: &'static str| damaged(n, &e);
                match opcode {
                    op::SCHEMA => {
                        let id = r.u16().ok_or_else(|| bad("a schema record cut short"))?;
                        let name = r.string().ok_or_else(|| bad("a schema name cut short"))?;
                        schemas.entry(id).or_insert_with(|| name.to_string());
                    }
                    op::CHANNEL => {
                        let short = || bad("a channel record cut short");
                        let id = r.u16().ok_or_else(short)?;
                        let schema_id = r.u16().ok_or_else(short)?;
                        let topic = r.string().ok_or_else(short)?;
                        let encoding = match r.string().ok_or_else(short)? {
                            "cdr" => Some(Encoding::Cdr),
                            "ros1" => Some(Encoding::Ros1),
                            _ => None,
                        };
                        channels.entry(id).or_insert_with(|| Channel {
                            topic: topic.to_string(),
                            encoding,
                            schema_id,
                        });
                    }
                    op::MESSAGE => {
                        let short = || bad("a message record cut short");
                        let channel_id = r.u16().ok_or_else(short)?;
                        // sequence (u32), log_time and publish_time (u64 each).
                        r.skip(4 + 8 + 8).ok_or_else(short)?;
                        let channel = channels
                            .get(&channel_id)
                            .ok_or_else(|| bad("a message on a channel the file never declares"))?;
                        let msg_type = schemas.get(&channel.schema_id).map_or("", |s| s.as_str());
                        n += 1;
                        let message = Message {
                            topic: &channel.topic,
                            msg_type,
                            encoding: channel.encoding,
                            data: r.0,
                        };
                        if f(message)?.is_break() {
                            return Ok(());
                        }
                    }
                    _ => {}
                }
                continue;
            }
        };
        let read = loop {
            match bytes.read(reader.insert(need)) {
                Ok(k) => break k,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
            }
        };
        reader.notify_read(read);
    }
    Ok(())
}

/// The unread rest of a record: little-endian fields, each `None` when the record ends first.
struct Fields<'a>(&'a [u8]);

impl<'a> Fields<'a> {
    fn take(&mut self, n: usize) -> Option<&'a [u8]> {
        if n > self.0.len() {
            return None;
        }
        let (head, rest) = self.0.split_at(n);
        self.0 = rest;
        Some(head)
    }

    fn skip(&mut self, n: usize) -> Option<()> {
        self.take(n).map(drop)
    }

    fn u16(&mut self) -> Option<u16> {
        Some(u16::from_le_bytes(self.take(2)?.try_into().ok()?))
    }

    /// An MCAP string: a u32 byte length, then UTF-8.
    fn string(&mut self) -> Option<&'a str> {
        let len = u32::from_le_bytes(self.take(4)?.try_into().ok()?);
        std::str::from_utf8(self.take(usize::try_from(len).ok()?)?).ok()
    }
}
