//! Episode and task metadata in both layouts: v2.1 keeps them in `meta/episodes.jsonl` and
//! `meta/tasks.jsonl`, one file per episode for frames and video; v3.0 keeps them in parquet
//! (`meta/episodes/chunk-*/file-*.parquet`, `meta/tasks.parquet`), with each episode's data and
//! video file indices and the span of the shared video that is its own.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::LeRobotError;
use super::info::{Info, Layout, Value};
use super::table::{self, Table};
use crate::roboreward::video::Span;

/// One episode as the metadata describes it.
#[derive(Debug, Clone)]
pub struct EpisodeMeta {
    /// `episode_index`.
    pub index: u64,
    /// Its tasks' texts (the first is the instruction).
    pub tasks: Vec<String>,
    /// Its number of frames, when the metadata says.
    pub length: Option<u64>,
    /// The parquet file with its frames.
    pub data: PathBuf,
    /// The camera's video file.
    pub video: PathBuf,
    /// Its span of that video (v3.0; v2.1's video is the episode's alone).
    pub span: Option<Span>,
}

/// Task texts by `task_index`.
pub fn tasks(dir: &Path, layout: Layout) -> Result<BTreeMap<u64, String>, LeRobotError> {
    match layout {
        Layout::V21 => {
            #[derive(Deserialize)]
            struct Line {
                task_index: u64,
                task: String,
            }
            let path = dir.join("meta/tasks.jsonl");
            Ok(jsonl::<Line>(&path)?
                .into_iter()
                .map(|l| (l.task_index, l.task))
                .collect())
        }
        Layout::V30 => {
            let path = dir.join("meta/tasks.parquet");
            exists(&path)?;
            // pandas writes the task text as the frame's index column.
            let t = Table::read(&path, &["task_index", "task", "__index_level_0__"])?;
            let i = t.require("task_index")?;
            let k = t
                .column("task")
                .or(t.column("__index_level_0__"))
                .ok_or_else(|| LeRobotError::invalid(&path, "has no task text column".into()))?;
            t.rows
                .iter()
                .map(|r| match (table::index(&r[i]), table::text(&r[k])) {
                    (Some(i), Some(text)) => Ok((i, text.to_string())),
                    _ => Err(LeRobotError::invalid(&path, format!("bad task row {r:?}"))),
                })
                .collect()
        }
    }
}

/// The episodes, in index order, with their files for `camera`.
pub fn episodes(
    dir: &Path,
    info: &Info,
    layout: Layout,
    camera: &str,
) -> Result<Vec<EpisodeMeta>, LeRobotError> {
    let video_template = info.video_path.as_deref().ok_or_else(|| {
        LeRobotError::invalid(&dir.join("meta/info.json"), "has no video_path".into())
    })?;
    let mut list = match layout {
        Layout::V21 => {
            #[derive(Deserialize)]
            struct Line {
                episode_index: u64,
                #[serde(default)]
                tasks: Vec<String>,
                length: Option<u64>,
            }
            jsonl::<Line>(&dir.join("meta/episodes.jsonl"))?
                .into_iter()
                .map(|l| {
                    let chunk = l.episode_index / info.chunks_size.max(1);
                    let values = [
                        ("episode_chunk", Value::Int(chunk)),
                        ("episode_index", Value::Int(l.episode_index)),
                        ("video_key", Value::Str(camera)),
                    ];
                    Ok(EpisodeMeta {
                        index: l.episode_index,
                        tasks: l.tasks,
                        length: l.length,
                        data: info.path(dir, &info.data_path, &values)?,
                        video: info.path(dir, video_template, &values)?,
                        span: None,
                    })
                })
                .collect::<Result<Vec<_>, LeRobotError>>()?
        }
        Layout::V30 => {
            let mut list = Vec::new();
            for path in parquet_files(&dir.join("meta/episodes"))? {
                list.extend(v3_episodes(dir, info, &path, camera, video_template)?);
            }
            list
        }
    };
    list.sort_by_key(|e| e.index);
    if list.is_empty() {
        return Err(LeRobotError::invalid(dir, "has no episodes".into()));
    }
    Ok(list)
}

fn v3_episodes(
    dir: &Path,
    info: &Info,
    path: &Path,
    camera: &str,
    video_template: &str,
) -> Result<Vec<EpisodeMeta>, LeRobotError> {
    let video = |k: &str| format!("videos/{camera}/{k}");
    let (vc, vf, vfrom, vto) = (
        video("chunk_index"),
        video("file_index"),
        video("from_timestamp"),
        video("to_timestamp"),
    );
    let t = Table::read(
        path,
        &[
            "episode_index",
            "tasks",
            "length",
            "data/chunk_index",
            "data/file_index",
            &vc,
            &vf,
            &vfrom,
            &vto,
        ],
    )?;
    let col = |name: &str| t.require(name);
    let (ep, tasks, len) = (col("episode_index")?, col("tasks")?, col("length")?);
    let (dc, df) = (col("data/chunk_index")?, col("data/file_index")?);
    let (vc, vf, vfrom, vto) = (col(&vc)?, col(&vf)?, col(&vfrom)?, col(&vto)?);
    t.rows
        .iter()
        .map(|r| {
            let bad = |what: &str| LeRobotError::invalid(path, format!("bad {what} in row {r:?}"));
            let int = |i: usize, what: &str| table::index(&r[i]).ok_or_else(|| bad(what));
            let num = |i: usize, what: &str| table::number(&r[i]).ok_or_else(|| bad(what));
            let data = [
                ("chunk_index", Value::Int(int(dc, "data/chunk_index")?)),
                ("file_index", Value::Int(int(df, "data/file_index")?)),
            ];
            let videos = [
                ("video_key", Value::Str(camera)),
                ("chunk_index", Value::Int(int(vc, "video chunk_index")?)),
                ("file_index", Value::Int(int(vf, "video file_index")?)),
            ];
            Ok(EpisodeMeta {
                index: int(ep, "episode_index")?,
                tasks: table::texts(&r[tasks]).ok_or_else(|| bad("tasks"))?,
                length: Some(int(len, "length")?),
                data: info.path(dir, &info.data_path, &data)?,
                video: info.path(dir, video_template, &videos)?,
                span: Some(Span {
                    from: num(vfrom, "video from_timestamp")?,
                    to: num(vto, "video to_timestamp")?,
                }),
            })
        })
        .collect()
}

/// `chunk-*/file-*.parquet` under `root`, sorted.
fn parquet_files(root: &Path) -> Result<Vec<PathBuf>, LeRobotError> {
    let list = |d: &Path| -> Result<Vec<PathBuf>, LeRobotError> {
        let mut v: Vec<PathBuf> = std::fs::read_dir(d)
            .map_err(|e| LeRobotError::invalid(d, format!("cannot read the folder: {e}")))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .collect();
        v.sort();
        Ok(v)
    };
    let mut files = Vec::new();
    for chunk in list(root)? {
        if chunk.is_dir() {
            files.extend(
                list(&chunk)?
                    .into_iter()
                    .filter(|f| f.extension().is_some_and(|e| e == "parquet")),
            );
        }
    }
    if files.is_empty() {
        return Err(LeRobotError::invalid(
            root,
            "has no chunk-*/file-*.parquet".into(),
        ));
    }
    Ok(files)
}

fn exists(path: &Path) -> Result<(), LeRobotError> {
    if path.is_file() {
        Ok(())
    } else {
        Err(LeRobotError::invalid(path, "does not exist".into()))
    }
}

fn jsonl<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<Vec<T>, LeRobotError> {
    exists(path)?;
    let text = std::fs::read_to_string(path)
        .map_err(|e| LeRobotError::invalid(path, format!("cannot read: {e}")))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            serde_json::from_str(l)
                .map_err(|e| LeRobotError::invalid(path, format!("line {}: {e}", i + 1)))
        })
        .collect()
}
