//! A one-slot mailbox between the DDS receive loop and the completion worker: a scan that arrives
//! while the previous one is still being completed replaces the waiting one, and the replaced scan
//! counts as dropped. A LiDAR node must stay on the newest scan; a queue would only add latency.

use std::sync::{Condvar, Mutex, MutexGuard};
use std::time::Duration;

struct Slot<T> {
    item: Option<T>,
    closed: bool,
    dropped: u64,
}

/// The newest item, waiting for one consumer.
pub struct Mailbox<T> {
    slot: Mutex<Slot<T>>,
    ready: Condvar,
}

impl<T> Default for Mailbox<T> {
    fn default() -> Self {
        Mailbox {
            slot: Mutex::new(Slot {
                item: None,
                closed: false,
                dropped: 0,
            }),
            ready: Condvar::new(),
        }
    }
}

impl<T> Mailbox<T> {
    // A panic while holding the lock leaves consistent data (plain fields), so poisoning is ignored.
    fn lock(&self) -> MutexGuard<'_, Slot<T>> {
        self.slot.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Puts `item` in the slot; returns the drop count when it replaced a waiting item.
    pub fn put(&self, item: T) -> Option<u64> {
        let mut s = self.lock();
        let replaced = s.item.replace(item).is_some();
        if replaced {
            s.dropped += 1;
        }
        let dropped = s.dropped;
        drop(s);
        self.ready.notify_one();
        replaced.then_some(dropped)
    }

    /// Waits for an item; `None` once the mailbox is closed (a waiting item is then discarded).
    pub fn take(&self) -> Option<T> {
        let mut s = self.lock();
        loop {
            if s.closed {
                return None;
            }
            if let Some(item) = s.item.take() {
                return Some(item);
            }
            s = self
                .ready
                .wait_timeout(s, Duration::from_millis(200))
                .unwrap_or_else(|p| p.into_inner())
                .0;
        }
    }

    /// Items replaced before the consumer took them.
    pub fn dropped(&self) -> u64 {
        self.lock().dropped
    }

    /// Wakes the consumer for good.
    pub fn close(&self) {
        self.lock().closed = true;
        self.ready.notify_all();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    #[test]
    fn only_the_newest_item_waits_and_the_rest_count_as_dropped() {
        let m = Mailbox::default();
        assert_eq!(m.put(1), None);
        assert_eq!(m.put(2), Some(1));
        assert_eq!(m.put(3), Some(2));
        assert_eq!(m.take(), Some(3));
        assert_eq!(m.put(4), None, "the slot was empty again");
        assert_eq!(m.dropped(), 2);
    }

    #[test]
    fn close_wakes_a_waiting_consumer() {
        let m = Arc::new(Mailbox::<u32>::default());
        let c = Arc::clone(&m);
        let t = std::thread::spawn(move || c.take());
        std::thread::sleep(Duration::from_millis(50));
        m.close();
        assert_eq!(t.join().unwrap(), None);
        m.put(5);
        assert_eq!(m.take(), None, "closed stays closed");
    }
}
