//! LeRobot datasets as trajectory manifests: `reward-head manifest --lerobot DIR` turns a
//! dataset of the v2.1 or v3.0 layout into the JSONL manifest that `embed` and `train` read, one
//! episode a line, its frames a span of the camera's video.
//!
//! LeRobot is how most open robot datasets ship now, and its layout is easy to get subtly wrong
//! by hand (v3.0 packs many episodes into one MP4 at their own timestamps). So the dataset is
//! read as lerobot writes it, every episode is checked against its frame table and its video
//! (frame counts, timestamps inside the video) and a bad dataset is refused, naming the file,
//! before anything is written.
//!
//! - [`info`]: `meta/info.json`, the layout version, features and path templates.
//! - [`episodes`]: episode and task metadata of both layouts.
//! - [`frames`]: the frame tables (counts, timestamps, task, reward, success).
//! - [`table`]: parquet reading.

pub mod episodes;
pub mod frames;
pub mod info;
pub mod table;

use std::collections::BTreeMap;
use std::path::{Component, Path, PathBuf};

use serde_json::json;
use thiserror::Error;

use super::manifest::RewardMap;
use super::video::{self, Span, VideoError};
use info::Info;

/// Why a LeRobot dataset cannot be turned into a manifest.
#[derive(Debug, Error)]
pub enum LeRobotError {
    /// A file is missing or wrong.
    #[error("{path}: {reason}")]
    Invalid {
        /// The file (or folder).
        path: String,
        /// What is wrong.
        reason: String,
    },
    /// The layout version is not one this reader knows.
    #[error("{path}: codebase_version {version:?} is not supported (this reads v2.1 and v3.0)")]
    Version {
        /// `meta/info.json`.
        path: String,
        /// Its `codebase_version`.
        version: String,
    },
    /// The camera asked for is not a video feature of the dataset.
    #[error("{path}: the dataset has no video feature {camera:?}; its cameras are: {available}")]
    Camera {
        /// `meta/info.json`.
        path: String,
        /// The camera asked for (empty when none was and the dataset has none).
        camera: String,
        /// The video features, comma-separated.
        available: String,
    },
    /// ffprobe could not read a video.
    #[error(transparent)]
    Video(#[from] VideoError),
}

impl LeRobotError {
    /// A problem with the file at `path`.
    pub fn invalid(path: &Path, reason: String) -> Self {
        Self::Invalid {
            path: path.display().to_string(),
            reason,
        }
    }
}

/// Where an episode's reward comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum RewardSource {
    /// A frame column's value at the episode's last frame (e.g. `next.reward`).
    Last(String),
    /// A frame column summed over the episode (`sum:next.reward`).
    Sum(String),
    /// 1 when `next.success` is true at the last frame, else 0 (`success`).
    Success,
}

impl std::str::FromStr for RewardSource {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Ok(match s {
            "" | "sum:" => return Err(format!("{s:?} names no reward column")),
            "success" => Self::Success,
            _ => match s.strip_prefix("sum:") {
                Some(c) => Self::Sum(c.to_string()),
                None => Self::Last(s.to_string()),
            },
        })
    }
}

/// The success column lerobot writes.
pub const SUCCESS: &str = "next.success";
/// The reward column lerobot writes.
pub const REWARD: &str = "next.reward";

/// What `reward-head manifest --lerobot` was asked for.
#[derive(Debug, Clone, Default)]
pub struct Options {
    /// The camera (video feature); the first one when `None`.
    pub camera: Option<String>,
    /// The reward; `next.reward` at the last frame when the dataset has it, else success.
    pub reward: Option<RewardSource>,
    /// Maps the rewards onto [0, 1] as they are written.
    pub reward_map: Option<RewardMap>,
    /// One instruction for every episode instead of its task text.
    pub instruction: Option<String>,
    /// The manifest's `dataset` name; the folder's name when `None`.
    pub dataset: Option<String>,
}

/// One episode, checked, as a manifest line will have it.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    /// `episode_index`.
    pub index: u64,
    /// The task text (or the instruction given).
    pub instruction: String,
    /// The reward, after the reward map.
    pub reward: f64,
    /// The reward as the dataset has it.
    pub raw_reward: f64,
    /// `next.success` at the last frame, when the dataset has it.
    pub success: Option<bool>,
    /// The parquet file with its frames.
    pub data: PathBuf,
    /// The camera's video file.
    pub video: PathBuf,
    /// The episode's span of it.
    pub span: Span,
    /// Its frames.
    pub frames: u64,
}

/// A LeRobot dataset read and checked.
#[derive(Debug, Clone)]
pub struct Dataset {
    /// Its folder.
    pub dir: PathBuf,
    /// `codebase_version`.
    pub version: String,
    /// The camera read.
    pub camera: String,
    /// The manifest's `dataset` name.
    pub name: String,
    /// Its episodes, in index order.
    pub episodes: Vec<Episode>,
}

impl Dataset {
    /// Reads and checks the dataset at `dir` (ffprobe reads each video's timestamps).
    pub fn read(dir: &Path, options: &Options) -> Result<Self, LeRobotError> {
        let (info, layout) = Info::read(dir)?;
        let camera = info.camera(dir, options.camera.as_deref())?;
        let has = |c: &str| info.has(c);
        let reward = match &options.reward {
            Some(r) => r.clone(),
            None if has(REWARD) => RewardSource::Last(REWARD.into()),
            None if has(SUCCESS) => RewardSource::Success,
            None => {
                return Err(LeRobotError::invalid(
                    &dir.join("meta/info.json"),
                    format!(
                        "has neither {REWARD:?} nor {SUCCESS:?}: say where the reward is with \
                         --reward COLUMN, sum:COLUMN or success"
                    ),
                ));
            }
        };
        let column = match &reward {
            RewardSource::Last(c) | RewardSource::Sum(c) => Some(c.as_str()),
            RewardSource::Success => None,
        };
        if let Some(c) = column.filter(|c| !has(c)) {
            return Err(LeRobotError::invalid(
                &dir.join("meta/info.json"),
                format!("has no feature {c:?} for --reward"),
            ));
        }
        if reward == RewardSource::Success && !has(SUCCESS) {
            return Err(LeRobotError::invalid(
                &dir.join("meta/info.json"),
                format!("has no feature {SUCCESS:?} for --reward success"),
            ));
        }
        let success = has(SUCCESS).then_some(SUCCESS);
        let tasks = episodes::tasks(dir, layout)?;
        let metas = episodes::episodes(dir, &info, layout, &camera)?;
        let mut tables: BTreeMap<PathBuf, BTreeMap<u64, frames::EpisodeFrames>> = BTreeMap::new();
        for m in &metas {
            if !m.data.is_file() {
                return Err(LeRobotError::invalid(
                    &m.data,
                    format!("does not exist (the frames of episode {})", m.index),
                ));
            }
            if !m.video.is_file() {
                return Err(LeRobotError::invalid(
                    &m.video,
                    format!("does not exist (camera {camera} of episode {})", m.index),
                ));
            }
            if !tables.contains_key(&m.data) {
                tables.insert(m.data.clone(), frames::read(&m.data, column, success)?);
            }
        }
        let mut list = Vec::with_capacity(metas.len());
        for m in &metas {
            let f = tables[&m.data].get(&m.index).ok_or_else(|| {
                LeRobotError::invalid(&m.data, format!("has no frames of episode {}", m.index))
            })?;
            list.push(episode(m, f, &info, &tasks, &reward, options)?);
        }
        check_videos(&list)?;
        if options.reward_map.is_none()
            && let Some(e) = list.iter().find(|e| !(0.0..=1.0).contains(&e.reward))
        {
            let (lo, hi) = list.iter().fold((f64::MAX, f64::MIN), |(lo, hi), e| {
                (lo.min(e.raw_reward), hi.max(e.raw_reward))
            });
            return Err(LeRobotError::invalid(
                &e.data,
                format!(
                    "episode {}'s reward {} is outside [0, 1] (the rewards run from {lo} to \
                     {hi}): pass --reward-map LOW:HIGH",
                    e.index, e.raw_reward
                ),
            ));
        }
        let name = options.dataset.clone().unwrap_or_else(|| {
            dir.canonicalize()
                .ok()
                .and_then(|d| d.file_name().map(|n| n.to_string_lossy().into_owned()))
                .unwrap_or_else(|| "lerobot".into())
        });
        Ok(Self {
            dir: dir.to_path_buf(),
            version: info.codebase_version.clone(),
            camera,
            name,
            episodes: list,
        })
    }

    /// The manifest's lines, paths relative to `manifest`'s folder.
    pub fn manifest_lines(&self, manifest: &Path) -> Vec<String> {
        let base = manifest.parent().unwrap_or(Path::new("."));
        self.episodes
            .iter()
            .map(|e| {
                let mut line = json!({
                    "instruction": e.instruction,
                    "reward": e.reward,
                    "video": relative(&e.video, base),
                    "video_from": e.span.from,
                    "video_to": e.span.to,
                    "dataset": self.name,
                    "meta": {
                        "lerobot": self.version,
                        "episode_index": e.index,
                        "camera": self.camera,
                        "frames": e.frames,
                        "raw_reward": e.raw_reward,
                    },
                });
                if let Some(s) = e.success {
                    line["success"] = json!(s);
                }
                line.to_string()
            })
            .collect()
    }

    /// Writes the manifest to `path` atomically (a temporary file renamed into place).
    pub fn write_manifest(&self, path: &Path) -> Result<(), LeRobotError> {
        let failed = |e: std::io::Error| LeRobotError::invalid(path, format!("cannot write: {e}"));
        let dir = path.parent().filter(|p| !p.as_os_str().is_empty());
        if let Some(d) = dir {
            std::fs::create_dir_all(d).map_err(failed)?;
        }
        let mut text = self.manifest_lines(path).join("\n");
        text.push('\n');
        let tmp = tempfile::NamedTempFile::new_in(dir.unwrap_or(Path::new("."))).map_err(failed)?;
        std::fs::write(tmp.path(), text).map_err(failed)?;
        tmp.persist(path).map_err(|e| failed(e.error))?;
        Ok(())
    }
}

/// Checks one episode's frames against its metadata and makes its manifest entry.
fn episode(
    m: &episodes::EpisodeMeta,
    f: &frames::EpisodeFrames,
    info: &Info,
    tasks: &BTreeMap<u64, String>,
    reward: &RewardSource,
    options: &Options,
) -> Result<Episode, LeRobotError> {
    let bad =
        |reason: String| LeRobotError::invalid(&m.data, format!("episode {}: {reason}", m.index));
    if let Some(l) = m.length.filter(|&l| l != f.count) {
        return Err(bad(format!(
            "{} frames, but the episodes metadata says {l}",
            f.count
        )));
    }
    let mut indices = f.frame_indices.clone();
    indices.sort_unstable();
    if indices.iter().enumerate().any(|(i, &k)| k != i as u64) {
        return Err(bad("frame_index is not 0, 1, 2, ...".into()));
    }
    let interval = 1.0 / info.fps;
    let span = match m.span {
        Some(s) => s,
        // v2.1: the video is the episode's alone, its frames at the table's timestamps.
        None => Span {
            from: f.first_timestamp,
            to: f.last_timestamp + interval,
        },
    };
    let tolerance = interval / 2.0;
    if !(span.from >= 0.0 && span.to > span.from)
        || span.from + f.last_timestamp > span.to - interval + tolerance
    {
        return Err(LeRobotError::invalid(
            &m.video,
            format!(
                "episode {}: its timestamps (0 to {} s) do not fit its span [{}, {}) s of the video",
                m.index, f.last_timestamp, span.from, span.to
            ),
        ));
    }
    let instruction = match &options.instruction {
        Some(i) => i.clone(),
        None => f
            .task_index
            .and_then(|t| tasks.get(&t).cloned())
            .or_else(|| m.tasks.first().cloned())
            .filter(|t| !t.trim().is_empty())
            .ok_or_else(|| bad(format!("has no task text (task_index {:?})", f.task_index)))?,
    };
    let raw = match reward {
        RewardSource::Last(c) => f
            .reward_last
            .ok_or_else(|| bad(format!("no {c:?} value")))?,
        RewardSource::Sum(c) => f.reward_sum.ok_or_else(|| bad(format!("no {c:?} value")))?,
        RewardSource::Success => {
            let s = f
                .success_last
                .ok_or_else(|| bad(format!("no {SUCCESS:?} value")))?;
            f64::from(u8::from(s))
        }
    };
    let mapped = match options.reward_map {
        Some(map) => {
            let (lo, hi) = (map.low.min(map.high), map.low.max(map.high));
            if !(f64::from(lo)..=f64::from(hi)).contains(&raw) {
                return Err(bad(format!(
                    "reward {raw} is outside the scale {}:{} of --reward-map",
                    map.low, map.high
                )));
            }
            (raw - f64::from(map.low)) / f64::from(map.high - map.low)
        }
        None => raw,
    };
    Ok(Episode {
        index: m.index,
        instruction,
        reward: mapped,
        raw_reward: raw,
        success: f.success_last,
        data: m.data.clone(),
        video: m.video.clone(),
        span,
        frames: f.count,
    })
}

/// Checks with ffprobe that each episode's span of its video holds exactly its frames.
fn check_videos(list: &[Episode]) -> Result<(), LeRobotError> {
    let mut probed: BTreeMap<&Path, Vec<f64>> = BTreeMap::new();
    for e in list {
        if !probed.contains_key(e.video.as_path()) {
            probed.insert(&e.video, video::frame_times(&e.video, None)?);
        }
        let times = &probed[e.video.as_path()];
        let mut gaps: Vec<f64> = times.windows(2).map(|w| w[1] - w[0]).collect();
        gaps.sort_by(f64::total_cmp);
        let half = gaps.get(gaps.len() / 2).copied().unwrap_or(0.0) / 2.0;
        let inside = times
            .iter()
            .filter(|&&t| t >= e.span.from - half && t < e.span.to - half)
            .count() as u64;
        let end = times.last().map_or(0.0, |t| t + 2.0 * half);
        if inside != e.frames || e.span.to > end + half {
            return Err(LeRobotError::invalid(
                &e.video,
                format!(
                    "episode {}: its span [{}, {}) s holds {inside} video frames, but the episode \
                     has {} (the video's {} frames end at {end:.3} s)",
                    e.index,
                    e.span.from,
                    e.span.to,
                    e.frames,
                    times.len()
                ),
            ));
        }
    }
    Ok(())
}

/// `path` relative to the folder `base` (both made absolute), or absolute when they share no
/// root.
fn relative(path: &Path, base: &Path) -> String {
    let abs = |p: &Path| {
        std::path::absolute(p)
            .map(|p| {
                p.components().fold(PathBuf::new(), |mut acc, c| {
                    match c {
                        Component::CurDir => {}
                        Component::ParentDir => {
                            acc.pop();
                        }
                        c => acc.push(c),
                    }
                    acc
                })
            })
            .unwrap_or_else(|_| p.to_path_buf())
    };
    let (path, base) = (abs(path), abs(base));
    let (p, b): (Vec<_>, Vec<_>) = (path.components().collect(), base.components().collect());
    let common = p.iter().zip(&b).take_while(|(x, y)| x == y).count();
    if common == 0 {
        return path.display().to_string();
    }
    let mut out = PathBuf::new();
    for _ in common..b.len() {
        out.push("..");
    }
    for c in &p[common..] {
        out.push(c);
    }
    out.display().to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reward_sources_parse() {
        assert_eq!("success".parse(), Ok(RewardSource::Success));
        assert_eq!(
            "next.reward".parse(),
            Ok(RewardSource::Last("next.reward".into()))
        );
        assert_eq!(
            "sum:next.reward".parse(),
            Ok(RewardSource::Sum("next.reward".into()))
        );
        assert!("sum:".parse::<RewardSource>().is_err());
    }

    #[test]
    fn paths_are_relative_to_the_manifest() {
        assert_eq!(
            relative(Path::new("/a/b/v.mp4"), Path::new("/a/c")),
            "../b/v.mp4"
        );
        assert_eq!(
            relative(Path::new("/a/b/v.mp4"), Path::new("/a/b")),
            "v.mp4"
        );
        assert_eq!(
            relative(Path::new("/a/./b/../b/v.mp4"), Path::new("/a")),
            "b/v.mp4"
        );
    }
}
