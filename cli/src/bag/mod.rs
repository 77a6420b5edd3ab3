//! Recorded bags as run input: `--input FILE.bag` (ROS 1) or `--input FILE.mcap` (ROS 2's default
//! storage since Iron), one frame per `sensor_msgs/PointCloud2` message of one topic, in the order
//! the bag stores them.
//!
//! Read in two passes, message by message, never the whole bag in memory: [`Bag::open`] walks it once,
//! decodes every cloud of the topic, checks its layout and keeps only the header stamps, so a bag
//! without a cloud topic, a damaged or cut-short bag and clouds without x, y or z are refused before
//! the run writes anything, and `times.txt` is known before inference; [`Bag::clouds`] walks it again
//! and hands out the clouds the run still needs. The containers are read by crates (`rosbag` in
//! `ros1.rs`, Foxglove's `mcap` in `mcap.rs`); only the message struct is decoded here ([`cloud`]).

pub mod cloud;
mod mcap;
mod ros1;

use anyhow::{bail, ensure, Context, Result};
use cloud::{Cloud, Encoding, Stamp};
use lmsc_runtime::formats::pointcloud2::PointCloud2;
use lmsc_runtime::kitti;
use std::collections::BTreeMap;
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The two bag containers, told apart by extension.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    /// ROS 1 `.bag`.
    Ros1,
    /// `.mcap`, as ROS 2 (rosbag2's MCAP storage) writes it.
    Mcap,
}

impl Format {
    /// The bag format a path's extension names (`.bag`, `.mcap`, any case), if any.
    pub fn of(path: &Path) -> Option<Format> {
        let ext = path.extension()?.to_str()?.to_ascii_lowercase();
        match ext.as_str() {
            "bag" => Some(Format::Ros1),
            "mcap" => Some(Format::Mcap),
            _ => None,
        }
    }
}

/// One message as a container hands it out.
pub(crate) struct Message<'a> {
    topic: &'a str,
    /// `sensor_msgs/PointCloud2` (ROS 1) or `sensor_msgs/msg/PointCloud2` (ROS 2); empty if unknown.
    msg_type: &'a str,
    /// `None`: an MCAP channel encoding other than `cdr` and `ros1`.
    encoding: Option<Encoding>,
    data: &'a [u8],
}

fn is_cloud(msg_type: &str) -> bool {
    matches!(
        msg_type,
        "sensor_msgs/PointCloud2" | "sensor_msgs/msg/PointCloud2"
    )
}

/// Hands every message of the bag at `path` (or of its bytes in `memory`) to `f`, in file order.
fn visit(
    path: &Path,
    memory: Option<&[u8]>,
    format: Format,
    f: &mut dyn FnMut(Message<'_>) -> Result<ControlFlow<()>>,
) -> Result<()> {
    match (format, memory) {
        (Format::Ros1, None) => ros1::visit(path, f),
        (Format::Ros1, Some(_)) => bail!(
            "{}: a ROS 1 bag is read from its file (the rosbag crate maps it), not from memory",
            path.display()
        ),
        (Format::Mcap, None) => mcap::visit(path, f),
        (Format::Mcap, Some(bytes)) => mcap::visit_reader(bytes, bytes.len() as u64, path, f),
    }
}

fn decode<'a>(m: &Message<'a>) -> Result<Cloud<'a>> {
    let encoding = m.encoding.context(
        "the channel's message encoding is neither cdr (ROS 2) nor ros1, the two this reader decodes",
    )?;
    Cloud::decode(m.data, encoding)
}

/// What the first pass learned about one topic.
struct TopicScan {
    msg_type: String,
    messages: usize,
    /// Header stamps of the clouds decoded so far.
    stamps: Vec<Stamp>,
    /// The first cloud that could not be used; the pass decodes no more of this topic after it.
    error: Option<anyhow::Error>,
}

/// A bag whose clouds on one topic were all read once: their count and header stamps.
#[derive(Debug)]
pub struct Bag {
    path: PathBuf,
    /// The bag's bytes when it was opened from memory ([`Bag::from_bytes`]), not from `path`.
    memory: Option<Arc<[u8]>>,
    format: Format,
    topic: String,
    stamps: Vec<Stamp>,
}

impl Bag {
    /// Reads the whole bag once (see the module doc). `topic`: the cloud topic to use, `None` for the
    /// only PointCloud2 topic. `bad_layouts_are_frames`: a cloud whose layout is wrong (no x, sizes
    /// that do not add up) becomes a frame that fails when it is voxelized (`--keep-going`) instead of
    /// refusing the bag; a message whose bytes do not decode always refuses it (its stamp is unknown).
    pub fn open(path: &Path, topic: Option<&str>, bad_layouts_are_frames: bool) -> Result<Bag> {
        Bag::scan(path, None, topic, bad_layouts_are_frames)
    }

    /// [`Bag::open`] on an `.mcap` file's bytes in memory (a fuzzer's input); `name` stands for
    /// its path (extension, errors, [`Bag::stem`]).
    pub fn from_bytes(
        name: &Path,
        bytes: Arc<[u8]>,
        topic: Option<&str>,
        bad_layouts_are_frames: bool,
    ) -> Result<Bag> {
        Bag::scan(name, Some(bytes), topic, bad_layouts_are_frames)
    }

    fn scan(
        path: &Path,
        memory: Option<Arc<[u8]>>,
        topic: Option<&str>,
        bad_layouts_are_frames: bool,
    ) -> Result<Bag> {
        let format = Format::of(path)
            .with_context(|| format!("{} is not a .bag or .mcap file", path.display()))?;
        let mut topics: BTreeMap<String, TopicScan> = BTreeMap::new();
        visit(path, memory.as_deref(), format, &mut |m| {
            if !topics.contains_key(m.topic) {
                let scan = TopicScan {
                    msg_type: m.msg_type.to_string(),
                    messages: 0,
                    stamps: Vec::new(),
                    error: None,
                };
                topics.insert(m.topic.to_string(), scan);
            }
            let Some(t) = topics.get_mut(m.topic) else {
                return Ok(ControlFlow::Continue(()));
            };
            t.messages += 1;
            let wanted = is_cloud(m.msg_type) && topic.is_none_or(|w| w == m.topic);
            if !wanted || t.error.is_some() {
                return Ok(ControlFlow::Continue(()));
            }
            let n = t.stamps.len();
            let checked = decode(&m).and_then(|c| {
                if !bad_layouts_are_frames {
                    c.view()
                        .layout()
                        .with_context(|| format!("stamp {}", c.stamp))?;
                }
                Ok(c.stamp)
            });
            match checked {
                Ok(stamp) => t.stamps.push(stamp),
                Err(e) => {
                    let what = format!(
                        "{}: PointCloud2 message {n} on {} (frame {})",
                        path.display(),
                        m.topic,
                        kitti::frame_name(n)
                    );
                    t.error = Some(e.context(what));
                    if topic.is_some() {
                        return Ok(ControlFlow::Break(()));
                    }
                }
            }
            Ok(ControlFlow::Continue(()))
        })?;
        let chosen = choose_topic(path, &topics, topic)?;
        let Some(scan) = topics.remove(&chosen) else {
            bail!("{}: topic {chosen} vanished", path.display());
        };
        if let Some(e) = scan.error {
            return Err(e);
        }
        Ok(Bag {
            path: path.to_path_buf(),
            memory,
            format,
            topic: chosen,
            stamps: scan.stamps,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn topic(&self) -> &str {
        &self.topic
    }

    /// Clouds on the topic: the run's frames.
    pub fn len(&self) -> usize {
        self.stamps.len()
    }

    pub fn is_empty(&self) -> bool {
        self.stamps.is_empty()
    }

    /// The bag's file stem: its frames' sequence name in the output tree.
    pub fn stem(&self) -> String {
        self.path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default()
    }

    /// Where `--eval` looks for ground truth: `sequences/<stem>/voxels/` beside the bag, so a bag
    /// named after its sequence (`00.bag`) scores against the dataset root it lies in.
    pub fn truth_dir(&self) -> PathBuf {
        let dir = self.path.parent().unwrap_or(Path::new("."));
        kitti::Sequence::in_root(dir, &self.stem()).voxels()
    }

    /// `times.txt`: each cloud's header stamp in seconds, one line per frame, in frame order.
    pub fn times_txt(&self) -> String {
        self.stamps.iter().map(|s| format!("{s}\n")).collect()
    }

    /// Reads the bag again and calls `f` with each cloud whose index is in `wanted` (ascending), in
    /// bag order; stops after the last. A cloud that no longer decodes, or whose stamp differs from the
    /// first pass (the file changed), comes as an error for that frame.
    pub fn clouds(
        &self,
        wanted: &[usize],
        mut f: impl FnMut(usize, Result<&PointCloud2<'_>>) -> Result<()>,
    ) -> Result<()> {
        let mut next = 0;
        let mut index = 0;
        if wanted.is_empty() {
            return Ok(());
        }
        visit(&self.path, self.memory.as_deref(), self.format, &mut |m| {
            if m.topic != self.topic || !is_cloud(m.msg_type) {
                return Ok(ControlFlow::Continue(()));
            }
            let i = index;
            index += 1;
            if wanted.get(next) != Some(&i) {
                return Ok(ControlFlow::Continue(()));
            }
            next += 1;
            let cloud = decode(&m).and_then(|c| {
                ensure!(
                    self.stamps.get(i) == Some(&c.stamp),
                    "its stamp is {} now but was {} when the run started: was the bag changed?",
                    c.stamp,
                    self.stamps
                        .get(i)
                        .map_or("absent".to_string(), |s| s.to_string())
                );
                Ok(c)
            });
            match cloud {
                Ok(c) => f(i, Ok(&c.view()))?,
                Err(e) => f(i, Err(e))?,
            }
            Ok(if next == wanted.len() {
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            })
        })?;
        ensure!(
            next == wanted.len(),
            "{} holds fewer clouds on {} than when the run started ({index} of {}): was it changed?",
            self.path.display(),
            self.topic,
            self.len()
        );
        Ok(())
    }
}

/// The topic the run uses: the one asked for, which must carry PointCloud2, or the only PointCloud2
/// topic. Errors list what the bag holds.
fn choose_topic(
    path: &Path,
    topics: &BTreeMap<String, TopicScan>,
    wanted: Option<&str>,
) -> Result<String> {
    let listing = |clouds_only: bool| -> String {
        let items: Vec<String> = topics
            .iter()
            .filter(|(_, t)| !clouds_only || is_cloud(&t.msg_type))
            .map(|(name, t)| {
                let plural = if t.messages == 1 { "" } else { "s" };
                format!("{name} ({}, {} message{plural})", t.msg_type, t.messages)
            })
            .collect();
        if items.is_empty() {
            "none".to_string()
        } else {
            items.join(", ")
        }
    };
    ensure!(
        !topics.is_empty(),
        "{} holds no messages: nothing to complete",
        path.display()
    );
    if let Some(name) = wanted {
        let Some(t) = topics.get(name) else {
            bail!(
                "{} has no topic {name}; its PointCloud2 topics: {}",
                path.display(),
                listing(true)
            );
        };
        ensure!(
            is_cloud(&t.msg_type),
            "{}: topic {name} carries {}, not sensor_msgs/PointCloud2; its PointCloud2 topics: {}",
            path.display(),
            t.msg_type,
            listing(true)
        );
        return Ok(name.to_string());
    }
    let clouds: Vec<&String> = topics
        .iter()
        .filter(|(_, t)| is_cloud(&t.msg_type))
        .map(|(n, _)| n)
        .collect();
    match clouds.as_slice() {
        [one] => Ok((*one).clone()),
        [] => bail!(
            "{} has no sensor_msgs/PointCloud2 topic to complete (its topics: {})",
            path.display(),
            listing(false)
        ),
        _ => bail!(
            "{} has {} PointCloud2 topics: pick one with --topic NAME ({})",
            path.display(),
            clouds.len(),
            listing(true)
        ),
    }
}
