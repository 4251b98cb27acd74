//! The embedding cache: frozen-CLIP embeddings of a manifest's sampled frames and instructions,
//! computed once and trained on many times.
//!
//! A cache is a folder: `cache.json` says what it was built from (the manifest's SHA-256, the
//! CLIP's fingerprint, the frames kept), and `chunk-NNNNN.safetensors` files hold the embeddings
//! of consecutive trajectories with their records in the metadata. Each chunk is written
//! atomically, so an interrupted `reward-head embed` resumes at the first missing chunk and a
//! reader never sees half a chunk.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use safetensors::SafeTensors;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::manifest::RewardMap;
use crate::split::Split;
use reward_server::f32_tensors::{read, to_le_bytes, view};
use reward_server::trajectory::{features, sample_indices};

/// The `format` of caches this version reads and writes.
pub const FORMAT: &str = "reward-head-cache/1";

/// Why a cache cannot be read or written.
#[derive(Debug, Error)]
pub enum CacheError {
    /// A cache file could not be read or written.
    #[error("cache file {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A cache file is not what this version writes.
    #[error("cache file {path} is malformed: {reason}")]
    Malformed {
        /// The file.
        path: String,
        /// What is wrong.
        reason: String,
    },
    /// The cache is not finished.
    #[error(
        "cache {dir} is incomplete ({done} of {total} chunks); run `reward-head embed` again to finish it"
    )]
    Incomplete {
        /// The cache folder.
        dir: String,
        /// Chunks present.
        done: usize,
        /// Chunks expected.
        total: usize,
    },
    /// The cache lacks frames a request needs.
    #[error("{0}")]
    MissingFrames(String),
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CacheError + '_ {
    move |source| CacheError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// What a cache was built from (`cache.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CacheMeta {
    /// Always [`FORMAT`].
    pub format: String,
    /// The manifest, as given to `embed`.
    pub manifest: String,
    /// SHA-256 of the manifest's bytes.
    pub manifest_sha256: String,
    /// Fingerprint of the CLIP that computed the embeddings.
    pub clip_fingerprint: String,
    /// Size of one embedding.
    pub embedding_dim: usize,
    /// Frames sampled per trajectory (0 = all frames were embedded).
    pub frames: usize,
    /// Trajectories in the manifest.
    pub trajectories: usize,
    /// Trajectories per chunk file.
    pub chunk_size: usize,
    /// The score map applied to rewards, if any.
    pub reward_map: Option<RewardMap>,
}

impl CacheMeta {
    /// Number of chunk files a finished cache has.
    pub fn chunks(&self) -> usize {
        self.trajectories.div_ceil(self.chunk_size.max(1))
    }

    /// Reads `DIR/cache.json`, or `None` when the folder has none.
    pub fn read(dir: &Path) -> Result<Option<Self>, CacheError> {
        let path = dir.join("cache.json");
        if !path.exists() {
            return Ok(None);
        }
        let text = std::fs::read_to_string(&path).map_err(io(&path))?;
        let meta: Self = serde_json::from_str(&text).map_err(|e| CacheError::Malformed {
            path: path.display().to_string(),
            reason: e.to_string(),
        })?;
        if meta.format != FORMAT {
            return Err(CacheError::Malformed {
                path: path.display().to_string(),
                reason: format!("format {:?}, expected {FORMAT:?}", meta.format),
            });
        }
        Ok(Some(meta))
    }

    /// Writes `DIR/cache.json` atomically.
    pub fn write(&self, dir: &Path) -> Result<(), CacheError> {
        let path = dir.join("cache.json");
        let json = serde_json::to_vec_pretty(self).expect("meta serialises");
        reward_server::atomic_file::write(&path, &json).map_err(io(&path))
    }
}

/// One trajectory's labels and which of its frames were embedded.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Record {
    /// Its line in the manifest.
    pub line: usize,
    /// The instruction.
    pub instruction: String,
    /// The reward (after the reward map).
    pub reward: f32,
    /// Whether it succeeded, when known.
    pub success: Option<bool>,
    /// Its dataset, when named.
    pub dataset: Option<String>,
    /// Its split, when fixed by the manifest.
    pub split: Option<Split>,
    /// Frames in the trajectory.
    pub total_frames: usize,
    /// The frames embedded, increasing.
    pub frame_indices: Vec<usize>,
}

/// A trajectory with its embeddings.
#[derive(Debug, Clone, PartialEq)]
pub struct CachedTrajectory {
    /// Labels and frame indices.
    pub record: Record,
    /// One embedding per entry of `record.frame_indices`.
    pub frames: Vec<Vec<f32>>,
    /// The instruction's embedding.
    pub instruction: Vec<f32>,
}

impl CachedTrajectory {
    /// The mean-pooled head input for `n` sampled frames (0 = all), built by [`features`] as
    /// the server does.
    pub fn features(&self, n: usize) -> Result<Vec<f32>, CacheError> {
        let rows = self.sampled(n)?;
        Ok(features(rows, &self.instruction).expect("a trajectory has frames"))
    }

    /// The embeddings of the `n` frames the server samples (0 = all), in time order, repeats
    /// included: what any pooling reads.
    pub fn sampled(&self, n: usize) -> Result<Vec<&[f32]>, CacheError> {
        let wanted = sample_indices(self.record.total_frames, n);
        wanted
            .iter()
            .map(|f| {
                self.record
                    .frame_indices
                    .binary_search(f)
                    .map(|k| &self.frames[k][..])
                    .map_err(|_| {
                        CacheError::MissingFrames(format!(
                            "the cache has no embedding of frame {f} of the trajectory on line {} \
                             (it kept frames {:?}); embed with --frames all to train with {} frames",
                            self.record.line,
                            self.record.frame_indices,
                            if n == 0 { "all".to_string() } else { n.to_string() }
                        ))
                    })
            })
            .collect::<Result<Vec<_>, _>>()
    }
}

/// The path of chunk `k`.
pub fn chunk_path(dir: &Path, k: usize) -> PathBuf {
    dir.join(format!("chunk-{k:05}.safetensors"))
}

/// Writes trajectories as chunk `k`, atomically.
pub fn write_chunk(dir: &Path, k: usize, items: &[CachedTrajectory]) -> Result<(), CacheError> {
    let records: Vec<&Record> = items.iter().map(|t| &t.record).collect();
    let dim = items.first().map_or(0, |t| t.instruction.len());
    let frames = to_le_bytes(items.iter().flat_map(|t| t.frames.iter().flatten()));
    let instructions = to_le_bytes(items.iter().flat_map(|t| t.instruction.iter()));
    let n_frames: usize = items.iter().map(|t| t.frames.len()).sum();
    let meta = HashMap::from([
        ("format".to_string(), FORMAT.to_string()),
        (
            "records".to_string(),
            serde_json::to_string(&records).expect("records serialise"),
        ),
    ]);
    let bytes = safetensors::serialize(
        [
            ("frames", view(&frames, vec![n_frames, dim])),
            ("instructions", view(&instructions, vec![items.len(), dim])),
        ],
        Some(meta),
    )
    .expect("a chunk serialises");
    let path = chunk_path(dir, k);
    reward_server::atomic_file::write(&path, &bytes).map_err(io(&path))
}

/// Reads chunk file `path`.
fn read_chunk(path: &Path) -> Result<Vec<CachedTrajectory>, CacheError> {
    let malformed = |reason: String| CacheError::Malformed {
        path: path.display().to_string(),
        reason,
    };
    let bytes = std::fs::read(path).map_err(io(path))?;
    let (_, header) = SafeTensors::read_metadata(&bytes).map_err(|e| malformed(e.to_string()))?;
    let records: Vec<Record> = header
        .metadata()
        .as_ref()
        .and_then(|m| m.get("records"))
        .ok_or_else(|| malformed("no records in its metadata".into()))
        .and_then(|r| serde_json::from_str(r).map_err(|e| malformed(e.to_string())))?;
    let st = SafeTensors::deserialize(&bytes).map_err(|e| malformed(e.to_string()))?;
    let rows = |name: &str| -> Result<(usize, Vec<f32>), CacheError> {
        let (shape, values) = read(&st, name).map_err(malformed)?;
        Ok((shape.get(1).copied().unwrap_or(0), values))
    };
    let (dim, frames) = rows("frames")?;
    let (_, instructions) = rows("instructions")?;
    let n_frames: usize = records.iter().map(|r| r.frame_indices.len()).sum();
    if dim == 0 || frames.len() != n_frames * dim || instructions.len() != records.len() * dim {
        return Err(malformed(
            "embedding counts do not match the records".into(),
        ));
    }
    let mut frame_rows = frames.chunks_exact(dim).map(<[f32]>::to_vec);
    Ok(records
        .into_iter()
        .zip(instructions.chunks_exact(dim))
        .map(|(record, instruction)| CachedTrajectory {
            frames: frame_rows
                .by_ref()
                .take(record.frame_indices.len())
                .collect(),
            instruction: instruction.to_vec(),
            record,
        })
        .collect())
}

/// A finished cache, loaded into memory.
#[derive(Debug, Clone)]
pub struct Cache {
    /// What it was built from.
    pub meta: CacheMeta,
    /// Every trajectory, in manifest order.
    pub trajectories: Vec<CachedTrajectory>,
}

impl Cache {
    /// Loads the cache in `dir`; an unfinished cache is an error that says how to finish it.
    pub fn open(dir: &Path) -> Result<Self, CacheError> {
        let meta = CacheMeta::read(dir)?.ok_or_else(|| CacheError::Io {
            path: dir.join("cache.json").display().to_string(),
            source: std::io::Error::new(
                std::io::ErrorKind::NotFound,
                "not an embedding cache (no cache.json); make one with `reward-head embed`",
            ),
        })?;
        let done = (0..meta.chunks())
            .take_while(|&k| chunk_path(dir, k).exists())
            .count();
        if done < meta.chunks() {
            return Err(CacheError::Incomplete {
                dir: dir.display().to_string(),
                done,
                total: meta.chunks(),
            });
        }
        let mut trajectories = Vec::with_capacity(meta.trajectories);
        for k in 0..meta.chunks() {
            trajectories.extend(read_chunk(&chunk_path(dir, k))?);
        }
        if trajectories.len() != meta.trajectories {
            return Err(CacheError::Malformed {
                path: dir.display().to_string(),
                reason: format!(
                    "{} trajectories in the chunks, {} in cache.json",
                    trajectories.len(),
                    meta.trajectories
                ),
            });
        }
        Ok(Self { meta, trajectories })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use reward_server::trajectory::distinct_indices;

    fn traj(line: usize, total: usize, frames: usize) -> CachedTrajectory {
        let idx = distinct_indices(total, frames);
        CachedTrajectory {
            frames: idx.iter().map(|&i| vec![i as f32 + 1.0, 1.0]).collect(),
            instruction: vec![0.0, line as f32],
            record: Record {
                line,
                instruction: format!("task {line}"),
                reward: line as f32 / 10.0,
                success: Some(line.is_multiple_of(2)),
                dataset: None,
                split: Some(Split::Train),
                total_frames: total,
                frame_indices: idx,
            },
        }
    }

    #[test]
    fn chunks_round_trip_and_caches_load_whole() {
        let dir = tempfile::tempdir().unwrap();
        let items: Vec<_> = (1..=3).map(|l| traj(l, 30, 8)).collect();
        let meta = CacheMeta {
            format: FORMAT.into(),
            manifest: "m.jsonl".into(),
            manifest_sha256: "s".into(),
            clip_fingerprint: "f".into(),
            embedding_dim: 2,
            frames: 8,
            trajectories: 3,
            chunk_size: 2,
            reward_map: None,
        };
        meta.write(dir.path()).unwrap();
        write_chunk(dir.path(), 0, &items[..2]).unwrap();
        let e = Cache::open(dir.path()).unwrap_err();
        assert!(
            matches!(
                e,
                CacheError::Incomplete {
                    done: 1,
                    total: 2,
                    ..
                }
            ),
            "{e}"
        );
        write_chunk(dir.path(), 1, &items[2..]).unwrap();
        let cache = Cache::open(dir.path()).unwrap();
        assert_eq!(cache.meta, meta);
        assert_eq!(cache.trajectories, items);
    }

    #[test]
    fn features_use_the_kept_frames_and_name_missing_ones() {
        let t = traj(4, 30, 8);
        let z = t.features(8).unwrap();
        assert_eq!(z.len(), 4);
        let e = t.features(4).unwrap_err().to_string();
        assert!(e.contains("line 4") && e.contains("--frames all"), "{e}");
        let all = traj(4, 30, 0);
        assert!(all.features(4).is_ok() && all.features(0).is_ok());
    }
}
