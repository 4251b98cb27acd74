//! Trajectory datasets as JSONL manifests, one trajectory a line.
//!
//! A line is `{"instruction": str, "reward": float, "success": bool?, "frames": [paths]}` or the
//! same with `"video": path` instead of frames (with `"video_from"` and `"video_to"` in seconds when
//! the trajectory is a stretch of a longer video, as in LeRobot's v3.0 files); `"dataset"` (for per-dataset figures) and
//! `"split"` ("train" or "test") are optional and other fields are kept out of the way. This is
//! also the shape of common robot reward datasets (videos plus a metadata JSONL with instruction
//! and score); a score on another scale is mapped with a [`RewardMap`]. Paths are relative to the
//! manifest. The whole file is checked before anything is done with it, and every problem names
//! its line.

use std::path::{Path, PathBuf};

use serde::Deserialize;
use thiserror::Error;

/// Why a manifest cannot be used.
#[derive(Debug, Error)]
pub enum ManifestError {
    /// The manifest file could not be read.
    #[error("cannot read manifest {path}: {source}")]
    Io {
        /// The manifest.
        path: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// One line is wrong.
    #[error("{path}:{line}: {reason}")]
    Line {
        /// The manifest.
        path: String,
        /// 1-based line number.
        line: usize,
        /// What is wrong with it.
        reason: String,
    },
    /// The manifest has no trajectories.
    #[error("manifest {0} has no trajectories")]
    Empty(String),
}

/// A linear map from a dataset's score scale onto [0, 1], e.g. a 1-5 score with `1:5`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RewardMap {
    /// The score mapped to 0.
    pub low: f32,
    /// The score mapped to 1.
    pub high: f32,
}

impl std::str::FromStr for RewardMap {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let (a, b) = s
            .split_once(':')
            .ok_or_else(|| format!("reward map {s:?} is not LOW:HIGH (e.g. 1:5)"))?;
        let parse = |v: &str| {
            v.trim()
                .parse::<f32>()
                .map_err(|_| format!("reward map {s:?}: {v:?} is not a number"))
        };
        let (low, high) = (parse(a)?, parse(b)?);
        if !(low.is_finite() && high.is_finite() && low != high) {
            return Err(format!(
                "reward map {s:?} needs two different finite numbers"
            ));
        }
        Ok(Self { low, high })
    }
}

impl RewardMap {
    /// Maps a score, refusing one outside the scale.
    fn apply(&self, score: f32) -> Result<f32, String> {
        let (lo, hi) = (self.low.min(self.high), self.low.max(self.high));
        if !(lo..=hi).contains(&score) {
            return Err(format!(
                "reward {score} is outside the scale {}:{} of --reward-map",
                self.low, self.high
            ));
        }
        Ok((score - self.low) / (self.high - self.low))
    }
}

/// Where a trajectory's frames come from.
#[derive(Debug, Clone, PartialEq)]
pub enum FrameSource {
    /// Image files (PNG or JPEG), in time order.
    Frames(Vec<PathBuf>),
    /// A video file, decoded with ffmpeg.
    Video(PathBuf),
    /// The frames of a video shown within a time span (one episode of a longer file).
    VideoSpan(PathBuf, Span),
}

use super::video::Span;
use crate::split::Split;

/// One trajectory of a manifest.
#[derive(Debug, Clone, PartialEq)]
pub struct Entry {
    /// 1-based line number in the manifest.
    pub line: usize,
    /// The task instruction.
    pub instruction: String,
    /// The reward, after the reward map.
    pub reward: f32,
    /// Whether the trajectory succeeded, when known.
    pub success: Option<bool>,
    /// Its frames.
    pub source: FrameSource,
    /// The dataset it comes from, when the manifest mixes several.
    pub dataset: Option<String>,
    /// Its split, when the manifest fixes one.
    pub split: Option<Split>,
}

/// A checked manifest.
#[derive(Debug, Clone)]
pub struct Manifest {
    /// The manifest file.
    pub path: PathBuf,
    /// Its trajectories, in file order.
    pub entries: Vec<Entry>,
    /// SHA-256 of the file's bytes, hex.
    pub sha256: String,
}

/// The keys a manifest line may have; anything dataset-specific goes under `meta`, so a typo
/// ("rewrad") is an error, not a silently missing field.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawLine {
    instruction: Option<String>,
    #[serde(alias = "score")]
    reward: Option<f64>,
    success: Option<bool>,
    frames: Option<Vec<String>>,
    video: Option<String>,
    video_from: Option<f64>,
    video_to: Option<f64>,
    dataset: Option<String>,
    split: Option<Split>,
    /// Free-form annotations (the synthetic benchmark's task, goal and policy), kept unread.
    #[allow(dead_code)]
    meta: Option<serde_json::Value>,
}

impl Manifest {
    /// Reads and checks `path`: every line parses with known keys, every reward is in [0, 1] (after
    /// the reward map), every frame file is a PNG or JPEG whose header reads, every video exists.
    pub fn read(path: &Path, map: Option<RewardMap>) -> Result<Self, ManifestError> {
        let bytes = std::fs::read(path).map_err(|source| ManifestError::Io {
            path: path.display().to_string(),
            source,
        })?;
        let root = path.parent().unwrap_or(Path::new("."));
        let text = String::from_utf8_lossy(&bytes);
        let mut entries = Vec::new();
        for (i, line) in text.lines().enumerate() {
            if line.trim().is_empty() {
                continue;
            }
            let entry =
                parse_line(line, i + 1, root, map).map_err(|reason| ManifestError::Line {
                    path: path.display().to_string(),
                    line: i + 1,
                    reason,
                })?;
            entries.push(entry);
        }
        if entries.is_empty() {
            return Err(ManifestError::Empty(path.display().to_string()));
        }
        Ok(Self {
            path: path.to_path_buf(),
            entries,
            sha256: reward_server::head::hex_sha256(&bytes),
        })
    }
}

fn parse_line(
    line: &str,
    number: usize,
    root: &Path,
    map: Option<RewardMap>,
) -> Result<Entry, String> {
    let raw: RawLine = serde_json::from_str(line).map_err(|e| {
        let e = e.to_string();
        if e.starts_with("unknown field") {
            format!("{e}; put dataset-specific keys under \"meta\"")
        } else {
            format!("not valid JSON: {e}")
        }
    })?;
    let instruction = raw
        .instruction
        .filter(|s| !s.trim().is_empty())
        .ok_or("\"instruction\" is missing or empty")?;
    let score = raw.reward.ok_or("\"reward\" is missing")? as f32;
    if !score.is_finite() {
        return Err(format!("reward {score} is not a finite number"));
    }
    let reward = match map {
        Some(m) => m.apply(score)?,
        None if (0.0..=1.0).contains(&score) => score,
        None => {
            return Err(format!(
                "reward {score} is outside [0, 1]: pass --reward-map LOW:HIGH with the dataset's scale (e.g. 1:5)"
            ));
        }
    };
    let exists = |p: &str| {
        let full = root.join(p);
        if full.is_file() {
            Ok(full)
        } else {
            Err(format!("{} does not exist", full.display()))
        }
    };
    let spanned = raw.video_from.is_some() || raw.video_to.is_some();
    if raw.video.is_none() && spanned {
        return Err("\"video_from\" and \"video_to\" need a \"video\"".into());
    }
    let source = match (raw.frames, raw.video) {
        (Some(_), Some(_)) => return Err("give \"frames\" or \"video\", not both".into()),
        (None, None) => return Err("\"frames\" or \"video\" is missing".into()),
        (Some(frames), None) => {
            if frames.is_empty() {
                return Err("\"frames\" is empty".into());
            }
            FrameSource::Frames(
                frames
                    .iter()
                    .map(|f| {
                        let path = exists(f).map_err(|e| format!("frame {e}"))?;
                        readable_image(&path)?;
                        Ok(path)
                    })
                    .collect::<Result<_, String>>()?,
            )
        }
        (None, Some(video)) => {
            let path = exists(&video).map_err(|e| format!("video {e}"))?;
            match (raw.video_from, raw.video_to) {
                (None, None) => FrameSource::Video(path),
                (Some(from), Some(to)) if from.is_finite() && from >= 0.0 && to > from => {
                    FrameSource::VideoSpan(path, Span { from, to })
                }
                (Some(from), Some(to)) => {
                    return Err(format!(
                        "video span [{from}, {to}) is not a time range (0 <= from < to)"
                    ));
                }
                _ => return Err("give both \"video_from\" and \"video_to\", or neither".into()),
            }
        }
    };
    Ok(Entry {
        line: number,
        instruction,
        reward,
        success: raw.success,
        source,
        dataset: raw.dataset,
        split: raw.split,
    })
}

/// Checks that a frame file is a PNG or JPEG whose header reads (size only, nothing decoded).
fn readable_image(path: &Path) -> Result<(), String> {
    image::ImageReader::open(path)
        .and_then(|r| r.with_guessed_format())
        .map_err(|e| format!("frame {}: {e}", path.display()))?
        .into_dimensions()
        .map(|_| ())
        .map_err(|e| {
            format!(
                "frame {} is not a readable PNG or JPEG: {e}",
                path.display()
            )
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, lines: &[&str]) -> PathBuf {
        image::RgbImage::new(2, 2).save(dir.join("a.png")).unwrap();
        std::fs::write(dir.join("broken.png"), b"x").unwrap();
        std::fs::write(dir.join("v.mp4"), b"x").unwrap();
        let p = dir.join("m.jsonl");
        std::fs::write(&p, lines.join("\n")).unwrap();
        p
    }

    #[test]
    fn reads_frames_videos_and_optional_fields() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(
            dir.path(),
            &[
                r#"{"instruction": "turn red", "reward": 0.5, "frames": ["a.png", "a.png"], "meta": {"task": "color"}}"#,
                "",
                r#"{"instruction": "curl", "score": 4, "success": true, "video": "v.mp4", "dataset": "d", "split": "test"}"#,
                r#"{"instruction": "curl", "score": 2, "video": "v.mp4", "video_from": 1.5, "video_to": 2.5}"#,
            ],
        );
        let m = Manifest::read(&p, Some("0:8".parse().unwrap())).unwrap();
        assert_eq!(m.entries.len(), 3);
        assert_eq!(
            m.entries[2].source,
            FrameSource::VideoSpan(dir.path().join("v.mp4"), Span { from: 1.5, to: 2.5 })
        );
        assert_eq!(m.entries[0].line, 1);
        assert_eq!(m.entries[1].line, 3);
        assert!(matches!(&m.entries[0].source, FrameSource::Frames(f) if f.len() == 2));
        assert_eq!(
            m.entries[1].source,
            FrameSource::Video(dir.path().join("v.mp4"))
        );
        assert_eq!(m.entries[1].split, Some(Split::Test));
        assert_eq!(m.entries[1].success, Some(true));
        assert_eq!(m.sha256.len(), 64);
        let mapped = Manifest::read(&p, Some("0:8".parse().unwrap())).unwrap();
        assert_eq!(mapped.entries[1].reward, 0.5);
    }

    #[test]
    fn a_bad_line_is_named_by_number() {
        let dir = tempfile::tempdir().unwrap();
        let cases = [
            ("{not json", "not valid JSON"),
            (r#"{"reward": 1, "frames": ["a.png"]}"#, "instruction"),
            (r#"{"instruction": "x", "frames": ["a.png"]}"#, "reward"),
            (
                r#"{"instruction": "x", "reward": 1}"#,
                "\"frames\" or \"video\"",
            ),
            (
                r#"{"instruction": "x", "reward": 1, "frames": []}"#,
                "empty",
            ),
            (
                r#"{"instruction": "x", "reward": 1, "frames": ["b.png"]}"#,
                "b.png does not exist",
            ),
            (
                r#"{"instruction": "x", "reward": 1, "frames": ["a.png"], "video": "v.mp4"}"#,
                "not both",
            ),
            (
                r#"{"instruction": "x", "reward": 1, "frames": ["a.png"], "split": "dev"}"#,
                "not valid JSON",
            ),
            (
                r#"{"instruction": "x", "rewrad": 1, "frames": ["a.png"]}"#,
                "unknown field `rewrad`",
            ),
            (
                r#"{"instruction": "x", "reward": 4, "frames": ["a.png"]}"#,
                "outside [0, 1]: pass --reward-map",
            ),
            (
                r#"{"instruction": "x", "reward": 1, "video": "v.mp4", "video_from": 1}"#,
                "both \"video_from\" and \"video_to\"",
            ),
            (
                r#"{"instruction": "x", "reward": 1, "video": "v.mp4", "video_from": 2, "video_to": 1}"#,
                "not a time range",
            ),
            (
                r#"{"instruction": "x", "reward": 1, "frames": ["a.png"], "video_to": 1}"#,
                "need a \"video\"",
            ),
            (
                r#"{"instruction": "x", "reward": 1, "frames": ["broken.png"]}"#,
                "broken.png is not a readable PNG or JPEG",
            ),
        ];
        for (bad, expect) in cases {
            let p = write(
                dir.path(),
                &[
                    r#"{"instruction": "ok", "reward": 1, "frames": ["a.png"]}"#,
                    bad,
                ],
            );
            let e = Manifest::read(&p, None).unwrap_err().to_string();
            assert!(
                e.contains("m.jsonl:2: ") && e.contains(expect),
                "{bad}: {e}"
            );
        }
        let p = write(
            dir.path(),
            &[r#"{"instruction": "x", "reward": 7, "frames": ["a.png"]}"#],
        );
        let e = Manifest::read(&p, Some("1:5".parse().unwrap())).unwrap_err();
        assert!(e.to_string().contains(":1: reward 7 is outside"), "{e}");
        let p = write(dir.path(), &[""]);
        assert!(matches!(
            Manifest::read(&p, None),
            Err(ManifestError::Empty(_))
        ));
    }

    #[test]
    fn reward_maps_parse_and_map() {
        let m: RewardMap = "1:5".parse().unwrap();
        assert_eq!(m.apply(1.0).unwrap(), 0.0);
        assert_eq!(m.apply(3.0).unwrap(), 0.5);
        assert_eq!(m.apply(5.0).unwrap(), 1.0);
        assert!("5".parse::<RewardMap>().is_err());
        assert!("2:2".parse::<RewardMap>().is_err());
        assert!("a:2".parse::<RewardMap>().is_err());
    }
}
