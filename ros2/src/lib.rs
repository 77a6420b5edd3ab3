//! lmsc_node for ROS 2: LiDAR scans in as `sensor_msgs/msg/PointCloud2`, completed semantic voxels out,
//! on the LMSC runtime library and `ros2-client` (RustDDS), so no ROS install is needed; on the wire it
//! is one more participant beside rclcpp nodes (ROS 2 topic and type names, plain CDR).
//!
//! The node's behaviour is the ROS 1 node's (`ros/lmsc_node`): a one-slot mailbox keeps the newest scan
//! for a worker thread, outputs carry the input's header, hostile messages cost one throttled log line
//! and publish nothing. [`args`] and [`params`] read the command line as rcl does, [`tf`] finds the
//! sensor pose, [`output`] builds the messages ([`occupancy`] the 2D grid), [`node`] wires it to DDS.

pub mod args;
pub mod log;
pub mod mailbox;
pub mod msg;
pub mod node;
pub mod occupancy;
pub mod output;
pub mod params;
pub mod tf;
pub mod yaml;

use std::fmt;

/// Why the node could not start or could not complete a scan.
#[derive(Debug)]
pub enum Error {
    /// The command line or a parameter is wrong: the message names it. Exit status 2.
    Config(String),
    /// The models could not be opened or a completion failed.
    Engine(String),
    /// DDS (ros2-client / RustDDS) refused to create something.
    Dds(String),
    /// A received message is malformed: skipped with a log line.
    Message(String),
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::Config(m) | Error::Engine(m) | Error::Dds(m) | Error::Message(m) => {
                f.write_str(m)
            }
        }
    }
}

impl std::error::Error for Error {}
