//! An LRU cache of text embeddings keyed by the final prompt string.
//!
//! RL workers send the same instruction every step; with prompt ensembling that is 80 prompts.
//! The cache makes a repeated prompt cost a hash lookup instead of a text-tower run.

use std::num::NonZeroUsize;
use std::sync::{Arc, Mutex};

use lru::LruCache;

/// A shared, bounded map from prompt to its normalised embedding.
pub struct TextCache {
    inner: Option<Mutex<LruCache<String, Arc<[f32]>>>>,
}

impl TextCache {
    /// A cache of at most `capacity` prompts; 0 disables caching.
    pub fn new(capacity: usize) -> Self {
        Self {
            inner: NonZeroUsize::new(capacity).map(|c| Mutex::new(LruCache::new(c))),
        }
    }

    /// The embedding of `prompt` if cached, counting a hit or a miss.
    pub fn get(&self, prompt: &str) -> Option<Arc<[f32]>> {
        let found = self.inner.as_ref().and_then(|m| {
            m.lock()
                .unwrap_or_else(|p| p.into_inner())
                .get(prompt)
                .cloned()
        });
        match found {
            Some(_) => metrics::counter!("reward_text_cache_hits_total").increment(1),
            None => metrics::counter!("reward_text_cache_misses_total").increment(1),
        }
        found
    }

    /// Stores the embedding of `prompt`, evicting the least recently used one when full.
    pub fn put(&self, prompt: String, embedding: Arc<[f32]>) {
        if let Some(m) = &self.inner {
            m.lock()
                .unwrap_or_else(|p| p.into_inner())
                .put(prompt, embedding);
        }
    }

    /// Prompts cached now.
    pub fn len(&self) -> usize {
        self.inner
            .as_ref()
            .map_or(0, |m| m.lock().unwrap_or_else(|p| p.into_inner()).len())
    }

    /// Whether nothing is cached.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn evicts_the_least_recently_used_prompt() {
        let c = TextCache::new(2);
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
        let c = TextCache::new(0);
        c.put("a".into(), Arc::from(vec![1.0]));
        assert!(c.get("a").is_none());
        assert!(c.is_empty());
    }
}
