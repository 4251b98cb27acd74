//! An LRU cache of text embeddings keyed by the final prompt string.
//!
//! RL workers send the same instruction every step; with prompt ensembling that is 80 prompts.
//! The cache makes a repeated prompt cost a hash lookup instead of a text-tower run.

use std::num::NonZeroUsize;
use std::sync::{Arc, Mutex};

use lru::LruCache;

/// Bytes one entry costs beyond its prompt and embedding (map node, key and value headers).
const ENTRY_OVERHEAD: usize = 96;

/// A shared map from prompt to its normalised embedding, bounded in entries and in bytes.
pub(crate) struct TextCache {
    inner: Option<Mutex<Inner>>,
    max_bytes: usize,
}

struct Inner {
    lru: LruCache<String, Arc<[f32]>>,
    bytes: usize,
}

fn entry_bytes(prompt: &str, embedding: &[f32]) -> usize {
    prompt.len() + std::mem::size_of_val(embedding) + ENTRY_OVERHEAD
}

impl TextCache {
    /// A cache of at most `capacity` prompts and `max_bytes` bytes; 0 for either disables it.
    pub(crate) fn new(capacity: usize, max_bytes: usize) -> Self {
        Self {
            inner: NonZeroUsize::new(capacity)
                .filter(|_| max_bytes > 0)
                .map(|c| {
                    Mutex::new(Inner {
                        lru: LruCache::new(c),
                        bytes: 0,
                    })
                }),
            max_bytes,
        }
    }

    fn lock(&self) -> Option<std::sync::MutexGuard<'_, Inner>> {
        self.inner
            .as_ref()
            .map(|m| m.lock().unwrap_or_else(|p| p.into_inner()))
    }

    /// The embedding of `prompt` if cached, counting a hit or a miss.
    pub(crate) fn get(&self, prompt: &str) -> Option<Arc<[f32]>> {
        let found = self.lock().and_then(|mut c| c.lru.get(prompt).cloned());
        match found {
            Some(_) => metrics::counter!("reward_text_cache_hits_total").increment(1),
            None => metrics::counter!("reward_text_cache_misses_total").increment(1),
        }
        found
    }

    /// Stores the embedding of `prompt`, evicting the least recently used ones until both
    /// bounds hold. An entry larger than the whole byte bound is not stored.
    pub(crate) fn put(&self, prompt: String, embedding: Arc<[f32]>) {
        let size = entry_bytes(&prompt, &embedding);
        if size > self.max_bytes {
            return;
        }
        let Some(mut c) = self.lock() else { return };
        if let Some(old) = c.lru.peek(&prompt) {
            let old = entry_bytes(&prompt, old);
            c.bytes -= old;
        }
        let evicted = c.lru.push(prompt, embedding);
        if let Some((key, value)) = evicted {
            // `push` returns the replaced entry (already subtracted) or the evicted one.
            if c.lru.contains(&key) {
                // Same key replaced: already accounted for above.
            } else {
                c.bytes -= entry_bytes(&key, &value);
            }
        }
        c.bytes += size;
        while c.bytes > self.max_bytes {
            match c.lru.pop_lru() {
                Some((key, value)) => c.bytes -= entry_bytes(&key, &value),
                None => break,
            }
        }
        metrics::gauge!("reward_text_cache_bytes").set(c.bytes as f64);
    }

    /// Prompts cached now.
    #[cfg(test)]
    pub(crate) fn len(&self) -> usize {
        self.lock().map_or(0, |c| c.lru.len())
    }

    /// Bytes the cached entries take, by the cache's own accounting.
    #[cfg(test)]
    pub(crate) fn bytes(&self) -> usize {
        self.lock().map_or(0, |c| c.bytes)
    }

    /// Whether nothing is cached.
    #[cfg(test)]
    pub(crate) fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn evicts_the_least_recently_used_prompt() {
        let c = TextCache::new(2, 1 << 20);
        c.put("a".into(), Arc::from(vec![1.0]));
        c.put("b".into(), Arc::from(vec![2.0]));
        assert!(c.get("a").is_some()); // "b" is now the oldest
        c.put("c".into(), Arc::from(vec![3.0]));
        assert!(c.get("b").is_none());
        assert_eq!(c.get("a").unwrap()[0], 1.0);
        assert_eq!(c.len(), 2);
    }

    #[test]
    fn zero_capacity_caches_nothing() {
        let c = TextCache::new(0, 1 << 20);
        c.put("a".into(), Arc::from(vec![1.0]));
        assert!(c.get("a").is_none());
        assert!(c.is_empty());
    }

    #[test]
    fn bytes_are_bounded_whatever_the_prompts() {
        let c = TextCache::new(1000, 10_000);
        for i in 0..100 {
            c.put(format!("{i} {}", "x".repeat(1000)), Arc::from(vec![0.5; 8]));
            assert!(c.bytes() <= 10_000, "{}", c.bytes());
        }
        assert!(c.len() < 10 && !c.is_empty(), "{}", c.len());
        // The newest entry survives; the oldest went first.
        assert!(c.get(&format!("99 {}", "x".repeat(1000))).is_some());
        assert!(c.get(&format!("0 {}", "x".repeat(1000))).is_none());
        // One entry over the whole bound is not stored at all.
        c.put("y".repeat(20_000), Arc::from(vec![1.0]));
        assert!(c.get(&"y".repeat(20_000)).is_none());
        // Replacing a key keeps the accounting exact.
        let before = c.bytes();
        c.put(format!("99 {}", "x".repeat(1000)), Arc::from(vec![0.25; 8]));
        assert_eq!(c.bytes(), before);
    }
}
