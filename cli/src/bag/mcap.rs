//! MCAP files (ROS 2's default bag storage since Iron) through Foxglove's `mcap` crate: every
//! message in file order, read as a stream (memory bounded by the largest chunk, not the file).
//! Chunks may be uncompressed, lz4 or zstd.

use super::cloud::Encoding;
use super::Message;
use ::mcap::sans_io::LinearReaderOptions;
use anyhow::{Context, Result};
use std::io::BufReader;
use std::ops::ControlFlow;
use std::path::Path;

/// No record or decompressed chunk of a real recording comes near this; a larger declared length is
/// a damaged file, refused before the reader allocates for it.
const MAX_RECORD_BYTES: usize = 1 << 30;

/// Hands every message of the file to `f`, in file order, until `f` breaks. A file cut short is
/// reported after its last whole message.
pub(super) fn visit(
    path: &Path,
    f: &mut dyn FnMut(Message<'_>) -> Result<ControlFlow<()>>,
) -> Result<()> {
    let file =
        std::fs::File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let options = LinearReaderOptions::default().with_record_length_limit(MAX_RECORD_BYTES);
    let reader = ::mcap::io::MessageReader::new_with_options(BufReader::new(file), options);
    for (n, m) in reader.enumerate() {
        let m = m.map_err(|e| {
            anyhow::anyhow!(
                "{} is damaged or cut short after {n} messages ({e}); the mcap tool's `mcap recover` \
                 salvages the messages of a cut-off recording",
                path.display()
            )
        })?;
        let channel = &m.channel;
        let encoding = match channel.message_encoding.as_str() {
            "cdr" => Some(Encoding::Cdr),
            "ros1" => Some(Encoding::Ros1),
            _ => None,
        };
        let message = Message {
            topic: &channel.topic,
            msg_type: channel.schema.as_ref().map_or("", |s| s.name.as_str()),
            encoding,
            data: &m.data,
        };
        if f(message)?.is_break() {
            break;
        }
    }
    Ok(())
}
