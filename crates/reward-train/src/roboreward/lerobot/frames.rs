//! The frame tables: per episode, how many frames, their timestamps, task and the reward and
//! success columns at the last frame (and the reward summed), read once per parquet file.

use std::collections::BTreeMap;
use std::path::Path;

use super::LeRobotError;
use super::table::{self, Table};

/// What a manifest needs of one episode's frames.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct EpisodeFrames {
    /// Frames in the table.
    pub count: u64,
    /// `frame_index` of each frame, in table order.
    pub frame_indices: Vec<u64>,
    /// `timestamp` of the first and the last frame (by `frame_index`).
    pub first_timestamp: f64,
    /// See `first_timestamp`.
    pub last_timestamp: f64,
    /// `task_index` of the first frame.
    pub task_index: Option<u64>,
    /// The reward column at the last frame.
    pub reward_last: Option<f64>,
    /// The reward column summed over the episode.
    pub reward_sum: Option<f64>,
    /// `next.success` at the last frame.
    pub success_last: Option<bool>,
}

/// Reads `path`'s frames, grouped by `episode_index`, with `reward` as the reward column and
/// `success` as the success column (either may be absent from the file).
pub fn read(
    path: &Path,
    reward: Option<&str>,
    success: Option<&str>,
) -> Result<BTreeMap<u64, EpisodeFrames>, LeRobotError> {
    let mut wanted = vec!["episode_index", "frame_index", "timestamp", "task_index"];
    wanted.extend(reward);
    wanted.extend(success);
    let t = Table::read(path, &wanted)?;
    let (ep, fi, ts) = (
        t.require("episode_index")?,
        t.require("frame_index")?,
        t.require("timestamp")?,
    );
    let task = t.column("task_index");
    let reward = reward.map(|r| t.require(r)).transpose()?;
    let success = success.and_then(|s| t.column(s));
    let mut out: BTreeMap<u64, (EpisodeFrames, u64, u64)> = BTreeMap::new();
    for (n, r) in t.rows.iter().enumerate() {
        let bad = |what: &str| LeRobotError::invalid(path, format!("row {n}: bad {what}"));
        let episode = table::index(&r[ep]).ok_or_else(|| bad("episode_index"))?;
        let frame = table::index(&r[fi]).ok_or_else(|| bad("frame_index"))?;
        let time = table::number(&r[ts]).ok_or_else(|| bad("timestamp"))?;
        let value = reward
            .map(|i| table::number(&r[i]).ok_or_else(|| bad("reward")))
            .transpose()?;
        let done = success.and_then(|i| table::number(&r[i])).map(|v| v != 0.0);
        let (e, lowest, highest) = out
            .entry(episode)
            .or_insert_with(|| (EpisodeFrames::default(), u64::MAX, 0));
        e.count += 1;
        e.frame_indices.push(frame);
        if frame < *lowest {
            *lowest = frame;
            e.first_timestamp = time;
            e.task_index = task.and_then(|i| table::index(&r[i]));
        }
        if frame >= *highest {
            *highest = frame;
            e.last_timestamp = time;
            e.reward_last = value;
            e.success_last = done;
        }
        if let Some(v) = value {
            *e.reward_sum.get_or_insert(0.0) += v;
        }
    }
    Ok(out.into_iter().map(|(k, (e, _, _))| (k, e)).collect())
}
