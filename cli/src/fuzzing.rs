//! Entry points for the bag readers' fuzz targets (`fuzz/`) and the stable replay of their corpus
//! (`cli/tests/fuzz_corpus.rs`), beside the runtime's readers in `lmsc_runtime::fuzzing`. Not an
//! API: each takes arbitrary bytes and accepts `Ok` and `Err` alike.

use crate::bag::cloud::{Cloud, Encoding};
use crate::bag::Bag;
use lmsc_runtime::fuzzing::{scratch_file, Entry};
use std::io;
use std::path::Path;
use std::sync::Arc;

/// Every target, by name (the fuzz binaries and corpus folders).
pub const TARGETS: &[(&str, Entry)] = &[
    ("bag_ros1", bag_ros1),
    ("bag_mcap", bag_mcap),
    ("bag_cloud", bag_cloud),
];

/// Opens a bag (both passes: the scan, then every cloud) and validates each cloud.
fn bag(open: impl Fn(bool) -> anyhow::Result<Bag>) {
    for strict in [false, true] {
        let Ok(bag) = open(strict) else {
            continue;
        };
        let all: Vec<usize> = (0..bag.len()).collect();
        let _ = bag.clouds(&all, |_, c| {
            if let Ok(c) = c {
                let _ = c.layout();
            }
            Ok(())
        });
    }
}

/// A ROS 1 `.bag`, through a scratch file: the `rosbag` crate maps its file.
pub fn bag_ros1(data: &[u8]) -> io::Result<()> {
    let path = scratch_file("fuzz.bag", data)?;
    bag(|strict| Bag::open(&path, None, strict));
    Ok(())
}

/// An `.mcap` file, in memory.
pub fn bag_mcap(data: &[u8]) -> io::Result<()> {
    let bytes: Arc<[u8]> = data.into();
    bag(|strict| Bag::from_bytes(Path::new("fuzz.mcap"), bytes.clone(), None, strict));
    Ok(())
}

/// One serialized `sensor_msgs/PointCloud2` message, as ROS 1 and as CDR.
pub fn bag_cloud(data: &[u8]) -> io::Result<()> {
    for encoding in [Encoding::Ros1, Encoding::Cdr] {
        if let Ok(c) = Cloud::decode(data, encoding) {
            let _ = c.view().layout();
        }
    }
    Ok(())
}
