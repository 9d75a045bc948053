//! A bounded store of items by id: at most a number of items and of bytes, the least recently
//! used dropped first.

use std::collections::VecDeque;

/// A store's budget: how many items and how many bytes it holds at most.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StoreLimits {
    /// Items at most.
    pub max_items: usize,
    /// Bytes at most: an image's decoded pixels, a costmap's costs and PNG, an elicitation's
    /// candidate overlays.
    pub max_bytes: usize,
}

impl StoreLimits {
    /// A budget of `max_items` items and `max_bytes` bytes.
    pub const fn new(max_items: usize, max_bytes: usize) -> Self {
        Self {
            max_items,
            max_bytes,
        }
    }
}

/// The memory an item holds, in bytes.
pub(super) trait Weigh {
    fn bytes(&self) -> usize;
}

impl<T: Weigh> Weigh for std::sync::Arc<T> {
    fn bytes(&self) -> usize {
        T::bytes(self)
    }
}

impl<T: Weigh> Weigh for std::sync::Mutex<T> {
    fn bytes(&self) -> usize {
        self.lock().map(|t| t.bytes()).unwrap_or(0)
    }
}

/// Items by id in order of use, least recent first.
pub(super) struct Store<T> {
    items: VecDeque<(u64, T, usize)>,
    limits: StoreLimits,
    bytes: usize,
}

impl<T: Clone + Weigh> Store<T> {
    pub(super) fn new(limits: StoreLimits) -> Self {
        Self {
            items: VecDeque::new(),
            limits,
            bytes: 0,
        }
    }

    /// Adds `item`, first dropping the least recently used items until it fits the budget
    /// (an item larger than the whole byte budget is kept alone).
    pub(super) fn insert(&mut self, id: u64, item: T) {
        let size = item.bytes();
        while !self.items.is_empty()
            && (self.items.len() >= self.limits.max_items.max(1)
                || self.bytes.saturating_add(size) > self.limits.max_bytes)
        {
            self.pop_oldest();
        }
        self.bytes = self.bytes.saturating_add(size);
        self.items.push_back((id, item, size));
    }

    fn pop_oldest(&mut self) {
        if let Some((_, _, size)) = self.items.pop_front() {
            self.bytes = self.bytes.saturating_sub(size);
        }
    }

    /// The item `id`, which becomes the most recently used.
    pub(super) fn get(&mut self, id: u64) -> Option<T> {
        let pos = self.items.iter().position(|(i, _, _)| *i == id)?;
        let entry = self.items.remove(pos)?;
        let item = entry.1.clone();
        self.items.push_back(entry);
        Some(item)
    }

    /// Re-weighs item `id` after it changed (an elicitation's overlays), evicting others to
    /// stay within the budget.
    pub(super) fn reweigh(&mut self, id: u64) {
        let Some(pos) = self.items.iter().position(|(i, _, _)| *i == id) else {
            return;
        };
        if let Some((_, item, _)) = self.items.remove(pos) {
            self.bytes = self.items.iter().map(|e| e.2).sum();
            self.insert(id, item);
        }
    }

    /// Bytes held, by the items' own account.
    #[cfg(test)]
    pub(super) fn bytes(&self) -> usize {
        self.bytes
    }

    #[cfg(test)]
    pub(super) fn len(&self) -> usize {
        self.items.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Clone)]
    struct Blob(usize);

    impl Weigh for Blob {
        fn bytes(&self) -> usize {
            self.0
        }
    }

    #[test]
    fn evicts_least_recently_used_by_count() {
        let mut store = Store::new(StoreLimits::new(2, 1000));
        store.insert(1, Blob(1));
        store.insert(2, Blob(1));
        assert!(store.get(1).is_some(), "1 is now the most recent");
        store.insert(3, Blob(1));
        assert!(store.get(2).is_none(), "2 was the least recently used");
        assert!(store.get(1).is_some() && store.get(3).is_some());
    }

    #[test]
    fn evicts_to_stay_within_the_byte_budget() {
        let mut store = Store::new(StoreLimits::new(16, 100));
        for id in 0..10 {
            store.insert(id, Blob(30));
            assert!(store.bytes() <= 100, "{}", store.bytes());
        }
        assert_eq!(store.len(), 3);
        assert!(store.get(9).is_some() && store.get(6).is_none());
        // One item over the whole budget is kept alone.
        store.insert(99, Blob(500));
        assert_eq!(store.len(), 1);
        assert!(store.get(99).is_some());
    }
}
