//! ROS 1 bags (`#ROSBAG V2.0`) through the `rosbag` crate: the connections from the index section,
//! then every message chunk by chunk (uncompressed, bz2 or lz4), in file order. The crate maps the
//! file, so only one decompressed chunk at a time is in memory.

use super::cloud::Encoding;
use super::Message;
use anyhow::{bail, ensure, Context, Result};
use rosbag::{ChunkRecord, IndexRecord, MessageRecord, RosBag};
use std::collections::HashMap;
use std::io::Read;
use std::ops::ControlFlow;
use std::path::Path;

const MAGIC: &[u8] = b"#ROSBAG V2.0\n";

/// Hands every message of the bag to `f`, in file order, until `f` breaks.
pub(super) fn visit(
    path: &Path,
    f: &mut dyn FnMut(Message<'_>) -> Result<ControlFlow<()>>,
) -> Result<()> {
    check_index_pos(path)?;
    let bag = RosBag::new(path).with_context(|| format!("cannot read {}", path.display()))?;
    let damaged = |e: rosbag::Error| {
        anyhow::anyhow!(
            "{} is damaged or cut short ({e}); `rosbag reindex` rebuilds the index of a bag whose \
             recording was cut off",
            path.display()
        )
    };
    let mut connections: HashMap<u32, (String, String)> = HashMap::new();
    for record in bag.index_records() {
        if let IndexRecord::Connection(c) = record.map_err(damaged)? {
            connections.insert(c.id, (c.topic.to_string(), c.tp.to_string()));
        }
    }
    for record in bag.chunk_records() {
        let ChunkRecord::Chunk(chunk) = record.map_err(damaged)? else {
            continue;
        };
        for m in chunk.messages() {
            match m.map_err(damaged)? {
                MessageRecord::Connection(c) => {
                    connections
                        .entry(c.id)
                        .or_insert_with(|| (c.topic.to_string(), c.tp.to_string()));
                }
                MessageRecord::MessageData(m) => {
                    let Some((topic, msg_type)) = connections.get(&m.conn_id) else {
                        bail!(
                            "{}: a message on connection {} that the bag never declares (a damaged bag)",
                            path.display(),
                            m.conn_id
                        );
                    };
                    let message = Message {
                        topic,
                        msg_type,
                        encoding: Some(Encoding::Ros1),
                        data: m.data,
                    };
                    if f(message)?.is_break() {
                        return Ok(());
                    }
                }
            }
        }
    }
    Ok(())
}

/// The `rosbag` crate slices the chunk section up to the bag header's `index_pos` without checking
/// it against the file, so a bag that was never closed (`index_pos` 0) or that was cut short would
/// make it panic. This reads that one field of the header record first and refuses such bags.
fn check_index_pos(path: &Path) -> Result<()> {
    let file =
        std::fs::File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let len = file
        .metadata()
        .with_context(|| format!("cannot read {}", path.display()))?
        .len();
    let mut head = Vec::new();
    (&file)
        .take(64 << 10)
        .read_to_end(&mut head)
        .with_context(|| format!("cannot read {}", path.display()))?;
    ensure!(
        head.starts_with(MAGIC),
        "{} is not a ROS 1 bag: it does not start with \"#ROSBAG V2.0\" (a ROS 2 bag is a folder with an \
         .mcap file; pass that file)",
        path.display()
    );
    let short = || format!("{} is cut short inside its bag header", path.display());
    let u32_at = |at: usize| -> Option<u64> {
        let b = head.get(at..at + 4)?;
        Some(u64::from(u32::from_le_bytes(b.try_into().ok()?)))
    };
    let mut at = MAGIC.len();
    let header_len = u32_at(at).with_context(short)? as usize;
    let header = head.get(at + 4..at + 4 + header_len).with_context(short)?;
    at += 4 + header_len;
    let data_len = u32_at(at).with_context(short)?;
    let start = (at + 4) as u64 + data_len;
    let mut index_pos = None;
    for field in fields(header) {
        if let Some(v) = field.with_context(short)?.strip_prefix(b"index_pos=") {
            let v: [u8; 8] = v.try_into().with_context(short)?;
            index_pos = Some(u64::from_le_bytes(v));
        }
    }
    let index_pos = index_pos.with_context(short)?;
    ensure!(
        index_pos != 0,
        "{} has no index: its recording was not closed; `rosbag reindex {}` rebuilds it",
        path.display(),
        path.display()
    );
    ensure!(
        (start..=len).contains(&index_pos),
        "{} is cut short: its index should start at byte {index_pos} but the file has {len} bytes \
         (an interrupted copy or recording; `rosbag reindex` recovers the messages of a cut-off recording)",
        path.display()
    );
    check_chunk_sizes(path, file, start, index_pos)
}

/// The `rosbag` crate reserves each chunk's declared uncompressed `size` (up to 4 GiB) before it
/// decompresses, so a damaged 7 KB bag could make it allocate 4 GiB (found by the `bag_ros1` fuzz
/// target). This walks the chunk section's record headers first and refuses a chunk that claims
/// more than 256 bytes per stored byte (at least 1 MiB), the cap the `.mcap` reader uses.
fn check_chunk_sizes(path: &Path, file: std::fs::File, start: u64, end: u64) -> Result<()> {
    use std::io::{BufReader, Seek, SeekFrom};
    let mut r = BufReader::new(file);
    let damaged = |at: u64| {
        format!(
            "{} is damaged: its record at byte {at} runs past its index",
            path.display()
        )
    };
    let mut at = start;
    while at < end {
        r.seek(SeekFrom::Start(at)).with_context(|| damaged(at))?;
        let mut n = [0u8; 4];
        r.read_exact(&mut n).with_context(|| damaged(at))?;
        let header_len = u64::from(u32::from_le_bytes(n));
        ensure!(at + 8 + header_len <= end, damaged(at));
        let mut header = vec![0u8; header_len as usize];
        r.read_exact(&mut header).with_context(|| damaged(at))?;
        r.read_exact(&mut n).with_context(|| damaged(at))?;
        let data_len = u64::from(u32::from_le_bytes(n));
        let (mut op, mut size) = (None, None);
        // A field cut short is left to the rosbag crate, which reports the bag damaged.
        for field in fields(&header).map_while(|f| f) {
            if let Some(v) = field.strip_prefix(b"op=") {
                op = v.first().copied();
            } else if let Some(v) = field.strip_prefix(b"size=") {
                size = v
                    .try_into()
                    .ok()
                    .map(|v: [u8; 4]| u64::from(u32::from_le_bytes(v)));
            }
        }
        if let (Some(0x05), Some(size)) = (op, size) {
            let cap = data_len.saturating_mul(256).max(1 << 20);
            ensure!(
                size <= cap,
                "{} is damaged: the chunk at byte {at} declares {size} bytes uncompressed from {data_len} \
                 stored (more than 256 per stored byte)",
                path.display()
            );
        }
        at += 8 + header_len + data_len;
    }
    Ok(())
}

/// The `name=value` fields of a record header (each a u32 length, then its bytes); `None` for a
/// field whose length runs past the header, after which nothing more is read.
fn fields(mut header: &[u8]) -> impl Iterator<Item = Option<&[u8]>> {
    std::iter::from_fn(move || {
        let (n, rest) = header.split_first_chunk::<4>()?;
        let n = u32::from_le_bytes(*n) as usize;
        let Some(field) = rest.get(..n) else {
            header = &[];
            return Some(None);
        };
        header = &rest[n..];
        Some(Some(field))
    })
}
