//! lmsc_node for ROS 2: `lmsc_ros2_node --ros-args -p models_dir:=DIR [-p scale:=4] [-r input:=/points]`.
//!
//! Exit status: 0 after SIGINT or SIGTERM, 2 for a bad command line or parameter, 1 when the models or
//! DDS fail. A second signal exits at once.

use lmsc_ros2::{args, node, params, Error};
use signal_hook::consts::{SIGINT, SIGTERM};
use signal_hook::iterator::Signals;
use std::time::Duration;

fn main() {
    std::process::exit(match run() {
        Ok(()) => 0,
        Err(e) => {
            eprintln!("lmsc_node: error: {e}");
            match e {
                Error::Config(_) => 2,
                _ => 1,
            }
        }
    })
}

fn run() -> Result<(), Error> {
    let a = args::parse(std::env::args().skip(1))?;
    if a.help {
        println!("{}", args::USAGE);
        return Ok(());
    }
    let (p, ignored) = params::load(&a)?;
    if !ignored.is_empty() {
        eprintln!(
            "lmsc_node: not this node's (from a wildcard section of a params file): {}",
            ignored.join(", ")
        );
    }
    let (stop_tx, stop_rx) = async_channel::bounded::<()>(1);
    let mut signals = Signals::new([SIGINT, SIGTERM])
        .map_err(|e| Error::Config(format!("cannot install the SIGINT handler: {e}")))?;
    std::thread::spawn(move || {
        let mut seen = 0;
        for _ in signals.forever() {
            seen += 1;
            if seen > 1 {
                eprintln!("lmsc_node: second signal; exiting now");
                std::process::exit(130);
            }
            let _ = stop_tx.try_send(());
        }
    });
    // Stop within a second of SIGINT: a 1:1 scan in flight (~1-2 s here) is not waited for.
    node::run(&a, p, stop_rx, Duration::from_millis(700))
}
