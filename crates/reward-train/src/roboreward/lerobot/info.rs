//! `meta/info.json`: the layout version, frame rate, features and file path templates that say
//! where every other file of a LeRobot dataset is.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::LeRobotError;

/// The dataset layouts this reader knows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// One parquet and one MP4 per episode, episodes and tasks in JSONL (lerobot 0.3).
    V21,
    /// Several episodes per parquet and MP4 file, metadata in parquet (lerobot 0.4 on).
    V30,
}

/// One feature (column or camera) of `info.json`.
#[derive(Debug, Clone, Deserialize)]
pub struct Feature {
    /// "video", "image", "float32", "int64", "bool", ...
    pub dtype: String,
}

/// The parts of `meta/info.json` a manifest needs.
#[derive(Debug, Clone, Deserialize)]
pub struct Info {
    /// "v2.1" or "v3.0".
    pub codebase_version: String,
    /// Frames per second of every episode.
    pub fps: f64,
    /// Columns and cameras by name, in the file's order (the first camera is the default).
    #[serde(deserialize_with = "in_order")]
    pub features: Vec<(String, Feature)>,
    /// Template of the frame tables' paths.
    pub data_path: String,
    /// Template of the videos' paths (null when the dataset has no videos).
    pub video_path: Option<String>,
    /// Episodes per chunk folder (v2.1's `episode_chunk` is `episode_index / chunks_size`).
    #[serde(default = "default_chunks_size")]
    pub chunks_size: u64,
    /// Episodes in the dataset.
    pub total_episodes: Option<u64>,
}

/// A JSON object's entries in the file's order.
fn in_order<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Vec<(String, Feature)>, D::Error> {
    struct Entries;
    impl<'de> serde::de::Visitor<'de> for Entries {
        type Value = Vec<(String, Feature)>;
        fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
            f.write_str("an object of features")
        }
        fn visit_map<A: serde::de::MapAccess<'de>>(
            self,
            mut map: A,
        ) -> Result<Self::Value, A::Error> {
            let mut out = Vec::new();
            while let Some(entry) = map.next_entry()? {
                out.push(entry);
            }
            Ok(out)
        }
    }
    d.deserialize_map(Entries)
}

fn default_chunks_size() -> u64 {
    1000
}

impl Info {
    /// Reads `DIR/meta/info.json`, refusing a layout version other than v2.1 or v3.0.
    pub fn read(dir: &Path) -> Result<(Self, Layout), LeRobotError> {
        let path = dir.join("meta/info.json");
        let bytes = std::fs::read(&path)
            .map_err(|e| LeRobotError::invalid(&path, format!("cannot read: {e}")))?;
        let info: Self = serde_json::from_slice(&bytes)
            .map_err(|e| LeRobotError::invalid(&path, format!("not a LeRobot info.json: {e}")))?;
        let layout = match info.codebase_version.as_str() {
            "v2.1" => Layout::V21,
            "v3.0" => Layout::V30,
            other => {
                return Err(LeRobotError::Version {
                    path: path.display().to_string(),
                    version: other.to_string(),
                });
            }
        };
        if !(info.fps.is_finite() && info.fps > 0.0) {
            return Err(LeRobotError::invalid(
                &path,
                format!("fps {} is not positive", info.fps),
            ));
        }
        Ok((info, layout))
    }

    /// Whether the dataset has the feature `name`.
    pub fn has(&self, name: &str) -> bool {
        self.features.iter().any(|(k, _)| k == name)
    }

    /// The video features, in the file's order.
    pub fn cameras(&self) -> Vec<&str> {
        self.features
            .iter()
            .filter(|(_, f)| f.dtype == "video")
            .map(|(k, _)| k.as_str())
            .collect()
    }

    /// The camera to read: `wanted`, or the first video feature when none is named.
    pub fn camera(&self, dir: &Path, wanted: Option<&str>) -> Result<String, LeRobotError> {
        let path = dir.join("meta/info.json").display().to_string();
        let cameras = self.cameras();
        let available = if cameras.is_empty() {
            "none".to_string()
        } else {
            cameras.join(", ")
        };
        match wanted {
            Some(c) if cameras.contains(&c) => Ok(c.to_string()),
            Some(c) => Err(LeRobotError::Camera {
                path,
                camera: c.to_string(),
                available,
            }),
            None => cameras
                .first()
                .map(|c| c.to_string())
                .ok_or(LeRobotError::Camera {
                    path,
                    camera: String::new(),
                    available,
                }),
        }
    }

    /// `dir` joined with a path template filled in with `values` (Python `{name}` and
    /// `{name:03d}` fields, as lerobot writes them).
    pub fn path(
        &self,
        dir: &Path,
        template: &str,
        values: &[(&str, Value<'_>)],
    ) -> Result<PathBuf, LeRobotError> {
        fill(template, values)
            .map(|p| dir.join(p))
            .map_err(|reason| LeRobotError::invalid(&dir.join("meta/info.json"), reason))
    }
}

/// A value for a path template field.
#[derive(Debug, Clone, Copy)]
pub enum Value<'a> {
    /// An integer (chunk, file or episode index).
    Int(u64),
    /// A string (a camera key).
    Str(&'a str),
}

fn fill(template: &str, values: &[(&str, Value<'_>)]) -> Result<String, String> {
    let mut out = String::new();
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let close = rest[open..]
            .find('}')
            .ok_or_else(|| format!("path template {template:?} has an unclosed '{{'"))?
            + open;
        let field = &rest[open + 1..close];
        let (name, spec) = field.split_once(':').unwrap_or((field, ""));
        let value = values
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, v)| *v)
            .ok_or_else(|| format!("path template {template:?} has an unknown field {{{name}}}"))?;
        match value {
            Value::Str(s) => out.push_str(s),
            Value::Int(v) => {
                let width = match spec {
                    "" => 0,
                    _ => spec
                        .strip_suffix('d')
                        .and_then(|w| w.parse::<usize>().ok())
                        .ok_or_else(|| {
                            format!("path template {template:?}: cannot format {{{field}}}")
                        })?,
                };
                out.push_str(&format!("{v:0width$}"));
            }
        }
        rest = &rest[close + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn templates_fill_like_python_format() {
        let v3 = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4";
        let values = [
            ("video_key", Value::Str("observation.images.top")),
            ("chunk_index", Value::Int(0)),
            ("file_index", Value::Int(12)),
        ];
        assert_eq!(
            fill(v3, &values).unwrap(),
            "videos/observation.images.top/chunk-000/file-012.mp4"
        );
        let v21 = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet";
        let values = [
            ("episode_chunk", Value::Int(1)),
            ("episode_index", Value::Int(1042)),
        ];
        assert_eq!(
            fill(v21, &values).unwrap(),
            "data/chunk-001/episode_001042.parquet"
        );
        assert!(
            fill("{nope}", &values)
                .unwrap_err()
                .contains("unknown field {nope}")
        );
        assert!(fill("a{episode_index", &values).is_err());
        assert_eq!(fill("e{episode_index}", &values).unwrap(), "e1042");
    }
}
