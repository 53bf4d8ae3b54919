//! A bounded hand-off between capture and encoding that drops the oldest item when full, so a
//! slow encoder or network costs stale frames, never memory or capture timing.

use std::collections::VecDeque;
use std::sync::{Condvar, Mutex, PoisonError};
use std::time::Duration;

#[derive(Debug)]
pub struct DropOldest<T> {
    inner: Mutex<Inner<T>>,
    ready: Condvar,
    capacity: usize,
}

#[derive(Debug)]
struct Inner<T> {
    items: VecDeque<T>,
    closed: bool,
}

/// What [`DropOldest::pop_timeout`] returns.
#[derive(Debug, PartialEq, Eq)]
pub enum Pop<T> {
    Item(T),
    TimedOut,
    /// Closed and drained.
    Closed,
}

impl<T> DropOldest<T> {
    /// A queue holding at most `capacity` items (at least 1). Room grows as items arrive, so
    /// a large bound costs nothing until it is used.
    pub fn new(capacity: usize) -> Self {
        let capacity = capacity.max(1);
        Self {
            inner: Mutex::new(Inner {
                items: VecDeque::new(),
                closed: false,
            }),
            ready: Condvar::new(),
            capacity,
        }
    }

    /// Adds `item`, returning the oldest item if one had to make room.
    pub fn push(&self, item: T) -> Option<T> {
        let mut inner = self.inner.lock().unwrap_or_else(PoisonError::into_inner);
        let dropped = if inner.items.len() >= self.capacity {
            inner.items.pop_front()
        } else {
            None
        };
        inner.items.push_back(item);
        drop(inner);
        self.ready.notify_one();
        dropped
    }

    /// Takes the oldest item, waiting up to `timeout` for one.
    pub fn pop_timeout(&self, timeout: Duration) -> Pop<T> {
        let inner = self.inner.lock().unwrap_or_else(PoisonError::into_inner);
        let (mut inner, _) = self
            .ready
            .wait_timeout_while(inner, timeout, |i| i.items.is_empty() && !i.closed)
            .unwrap_or_else(PoisonError::into_inner);
        match inner.items.pop_front() {
            Some(item) => Pop::Item(item),
            None if inner.closed => Pop::Closed,
            None => Pop::TimedOut,
        }
    }

    /// Wakes the consumer; it drains what is queued, then sees [`Pop::Closed`].
    pub fn close(&self) {
        self.inner
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .closed = true;
        self.ready.notify_all();
    }

    pub fn len(&self) -> usize {
        self.inner
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .items
            .len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn drops_the_oldest_when_full() {
        let q = DropOldest::new(2);
        assert_eq!(q.push(1), None);
        assert_eq!(q.push(2), None);
        assert_eq!(q.push(3), Some(1));
        assert_eq!(q.len(), 2);
        assert_eq!(q.pop_timeout(Duration::ZERO), Pop::Item(2));
        assert_eq!(q.pop_timeout(Duration::ZERO), Pop::Item(3));
        assert_eq!(q.pop_timeout(Duration::from_millis(5)), Pop::TimedOut);
    }

    /// The bound is not allocated up front: `new(usize::MAX)` once aborted the process.
    #[test]
    fn a_huge_bound_costs_nothing_until_used() {
        let q = DropOldest::new(usize::MAX);
        assert_eq!(q.push([0u8; 1024]), None);
        assert_eq!(q.len(), 1);
        assert_eq!(q.pop_timeout(Duration::ZERO), Pop::Item([0u8; 1024]));
    }

    #[test]
    fn close_drains_then_reports_closed() {
        let q = DropOldest::new(4);
        q.push("a");
        q.close();
        assert_eq!(q.pop_timeout(Duration::from_secs(1)), Pop::Item("a"));
        assert_eq!(q.pop_timeout(Duration::from_secs(1)), Pop::Closed);
    }

    #[test]
    fn wakes_a_waiting_consumer() {
        let q = std::sync::Arc::new(DropOldest::new(1));
        let consumer = {
            let q = q.clone();
            std::thread::spawn(move || q.pop_timeout(Duration::from_secs(10)))
        };
        q.push(42);
        assert_eq!(consumer.join().unwrap(), Pop::Item(42));
    }
}
