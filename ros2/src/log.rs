//! Log lines in rclcpp's console format (`[WARN] [1700000000.123456789] [lmsc_node]: ...`) on stderr,
//! with a per-kind throttle so that a stream of bad messages costs one line per period.

use std::collections::HashMap;
use std::sync::Mutex;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

/// Severity, in rcutils' order.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Level {
    Debug,
    Info,
    Warn,
    Error,
    Fatal,
}

impl Level {
    /// From `--log-level`'s spelling; `None` for anything else.
    pub fn parse(s: &str) -> Option<Level> {
        match s {
            "debug" => Some(Level::Debug),
            "info" => Some(Level::Info),
            "warn" => Some(Level::Warn),
            "error" => Some(Level::Error),
            "fatal" => Some(Level::Fatal),
            _ => None,
        }
    }

    fn tag(self) -> &'static str {
        match self {
            Level::Debug => "DEBUG",
            Level::Info => "INFO",
            Level::Warn => "WARN",
            Level::Error => "ERROR",
            Level::Fatal => "FATAL",
        }
    }
}

/// One node's logger.
pub struct Logger {
    name: String,
    threshold: Level,
    last: Mutex<HashMap<&'static str, Instant>>,
}

impl Logger {
    pub fn new(name: &str, threshold: Level) -> Logger {
        Logger {
            name: name.to_string(),
            threshold,
            last: Mutex::new(HashMap::new()),
        }
    }

    /// Writes one line at `level`.
    pub fn log(&self, level: Level, msg: &str) {
        if level < self.threshold {
            return;
        }
        let t = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .unwrap_or_default();
        eprintln!(
            "[{}] [{}.{:09}] [{}]: {msg}",
            level.tag(),
            t.as_secs(),
            t.subsec_nanos(),
            self.name
        );
    }

    /// Writes the line unless a line of the same `kind` was written less than `period` ago.
    pub fn throttled(
        &self,
        kind: &'static str,
        period: Duration,
        level: Level,
        msg: impl FnOnce() -> String,
    ) {
        {
            let mut last = self.last.lock().unwrap_or_else(|p| p.into_inner());
            let now = Instant::now();
            if last
                .get(kind)
                .is_some_and(|t| now.duration_since(*t) < period)
            {
                return;
            }
            last.insert(kind, now);
        }
        self.log(level, &msg());
    }

    pub fn info(&self, msg: &str) {
        self.log(Level::Info, msg)
    }

    pub fn warn(&self, msg: &str) {
        self.log(Level::Warn, msg)
    }

    pub fn error(&self, msg: &str) {
        self.log(Level::Error, msg)
    }
}
