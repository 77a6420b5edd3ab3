//! A fixed set of exclusive resources (ORT sessions, with or without scratch buffers) shared by threads:
//! a call takes a free one, else waits on one chosen round robin so waiters spread out.

use crate::error::{invalid, Result};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Mutex, MutexGuard};

pub struct Pool<T> {
    items: Vec<Mutex<T>>,
    next: AtomicUsize,
}

impl<T> Pool<T> {
    pub fn new(items: impl IntoIterator<Item = T>) -> Pool<T> {
        Pool {
            items: items.into_iter().map(Mutex::new).collect(),
            next: AtomicUsize::new(0),
        }
    }

    /// `name` says whose resource it is in the error after a panic poisoned it.
    pub fn acquire(&self, name: &str) -> Result<MutexGuard<'_, T>> {
        for item in &self.items {
            if let Ok(guard) = item.try_lock() {
                return Ok(guard);
            }
        }
        let n = self.items.len();
        let i = self.next.fetch_add(1, Ordering::Relaxed) % n.max(1);
        self.items
            .get(i)
            .ok_or_else(|| invalid!("{name} has no sessions"))?
            .lock()
            .map_err(|_| invalid!("an earlier call on {name} panicked; reopen the engine"))
    }
}
