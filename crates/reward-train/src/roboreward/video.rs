//! Video frames through the `ffmpeg` command-line tool: count the frames, decode only the ones a
//! trajectory samples.
//!
//! ffmpeg reads every format robot datasets ship (MP4, WebM, AVI, ...) and is one package away on
//! any machine; linking its libraries would tie the build to one version of them. Frames come
//! back as PNG files in a temporary folder, which the server decodes like any other frame.
//!
//! A trajectory may be a [`Span`] of a longer video (LeRobot's v3.0 files hold many episodes,
//! each at its own timestamps): its frames are found by their presentation timestamps, and
//! decoding seeks to the first one wanted instead of reading the file from its start.

use std::path::Path;
use std::process::Command;

use thiserror::Error;

/// Why frames could not be read from a video.
#[derive(Debug, Error)]
pub enum VideoError {
    /// ffmpeg or ffprobe is not installed.
    #[error(
        "reading {video} needs the `{tool}` command-line tool, which is not on PATH; install \
         ffmpeg (Debian: apt-get install ffmpeg) or list the trajectory's frames as image files"
    )]
    Missing {
        /// The tool that was not found.
        tool: &'static str,
        /// The video that needed it.
        video: String,
    },
    /// The tool ran and failed.
    #[error("{tool} failed on {video}: {message}")]
    Failed {
        /// The tool.
        tool: &'static str,
        /// The video.
        video: String,
        /// Its error output.
        message: String,
    },
}

fn run(tool: &'static str, video: &Path, args: &[&std::ffi::OsStr]) -> Result<Vec<u8>, VideoError> {
    let out = Command::new(tool).args(args).output().map_err(|e| {
        if e.kind() == std::io::ErrorKind::NotFound {
            VideoError::Missing {
                tool,
                video: video.display().to_string(),
            }
        } else {
            VideoError::Failed {
                tool,
                video: video.display().to_string(),
                message: e.to_string(),
            }
        }
    })?;
    if !out.status.success() {
        return Err(VideoError::Failed {
            tool,
            video: video.display().to_string(),
            message: String::from_utf8_lossy(&out.stderr).trim().to_string(),
        });
    }
    Ok(out.stdout)
}

/// Number of frames in the first video stream of `video` (counted from its packets).
pub fn frame_count(video: &Path) -> Result<usize, VideoError> {
    let out = run(
        "ffprobe",
        video,
        &[
            "-v".as_ref(),
            "error".as_ref(),
            "-select_streams".as_ref(),
            "v:0".as_ref(),
            "-count_packets".as_ref(),
            "-show_entries".as_ref(),
            "stream=nb_read_packets".as_ref(),
            "-of".as_ref(),
            "csv=p=0".as_ref(),
            video.as_os_str(),
        ],
    )?;
    let text = String::from_utf8_lossy(&out);
    text.trim()
        .trim_end_matches(',')
        .parse::<usize>()
        .ok()
        .filter(|&n| n > 0)
        .ok_or_else(|| VideoError::Failed {
            tool: "ffprobe",
            video: video.display().to_string(),
            message: format!("no video frames found (ffprobe said {:?})", text.trim()),
        })
}

/// PNG bytes of the frames at `indices` (0-based, strictly increasing) of `video`.
pub fn decode_frames(video: &Path, indices: &[usize]) -> Result<Vec<Vec<u8>>, VideoError> {
    let failed = |message: String| VideoError::Failed {
        tool: "ffmpeg",
        video: video.display().to_string(),
        message,
    };
    let dir = tempfile::tempdir().map_err(|e| failed(e.to_string()))?;
    let select = indices
        .iter()
        .map(|i| format!("eq(n\\,{i})"))
        .collect::<Vec<_>>()
        .join("+");
    let filter = format!("select='{select}'");
    let pattern = dir.path().join("%06d.png");
    run(
        "ffmpeg",
        video,
        &[
            "-v".as_ref(),
            "error".as_ref(),
            "-nostdin".as_ref(),
            "-i".as_ref(),
            video.as_os_str(),
            "-vf".as_ref(),
            filter.as_ref(),
            "-fps_mode".as_ref(),
            "passthrough".as_ref(),
            pattern.as_os_str(),
        ],
    )?;
    read_numbered_pngs(dir.path(), indices.len()).map_err(|got| {
        failed(format!(
            "decoded {got} of the {} frames asked for (frames {indices:?})",
            indices.len()
        ))
    })
}

/// ffmpeg's numbered output `000001.png`, `000002.png`, ... in `dir`: all `count` of them, or
/// how many there were.
fn read_numbered_pngs(dir: &Path, count: usize) -> Result<Vec<Vec<u8>>, usize> {
    let frames: Vec<Vec<u8>> = (1..=count)
        .map_while(|k| std::fs::read(dir.join(format!("{k:06}.png"))).ok())
        .collect();
    if frames.len() == count {
        Ok(frames)
    } else {
        Err(frames.len())
    }
}

/// A stretch of a video in seconds: the frames shown in `[from, to)`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Span {
    /// Timestamp of the first frame.
    pub from: f64,
    /// The end: the timestamp just after the last frame.
    pub to: f64,
}

/// Presentation timestamps (seconds, ascending) of the frames of the first video stream, only
/// those in `span` when one is given. A frame belongs to a span when its timestamp is in
/// `[from, to)` give or take half a frame interval, so rounded timestamps still land.
pub fn frame_times(video: &Path, span: Option<Span>) -> Result<Vec<f64>, VideoError> {
    let mut args: Vec<std::ffi::OsString> = [
        "-v",
        "error",
        "-select_streams",
        "v:0",
        "-show_entries",
        "packet=pts_time",
        "-of",
        "csv=p=0",
    ]
    .iter()
    .map(Into::into)
    .collect();
    if let Some(s) = span {
        // Read from the keyframe before the span to a little past its end, not the whole file.
        args.push("-read_intervals".into());
        args.push(format!("{}%{}", (s.from - 1.0).max(0.0), s.to + 1.0).into());
    }
    args.push(video.as_os_str().into());
    let refs: Vec<&std::ffi::OsStr> = args.iter().map(|a| a.as_os_str()).collect();
    let out = run("ffprobe", video, &refs)?;
    let mut times: Vec<f64> = String::from_utf8_lossy(&out)
        .lines()
        .filter_map(|l| l.trim().trim_end_matches(',').parse::<f64>().ok())
        .collect();
    times.sort_by(f64::total_cmp);
    times.dedup();
    let Some(s) = span else {
        return Ok(times);
    };
    let mut gaps: Vec<f64> = times.windows(2).map(|w| w[1] - w[0]).collect();
    gaps.sort_by(f64::total_cmp);
    let half = gaps.get(gaps.len() / 2).copied().unwrap_or(0.0) / 2.0;
    let read = times.first().copied().zip(times.last().copied());
    times.retain(|&t| t >= s.from - half && t < s.to - half);
    if times.is_empty() {
        return Err(VideoError::Failed {
            tool: "ffprobe",
            video: video.display().to_string(),
            message: match read {
                Some((a, b)) => format!(
                    "no frames in [{}, {}) s (frames read near it run from {a} to {b} s)",
                    s.from, s.to
                ),
                None => format!("no frames in [{}, {}) s", s.from, s.to),
            },
        });
    }
    Ok(times)
}

/// PNG bytes of the frames shown at `times` (ascending, as [`frame_times`] gives them).
pub fn decode_at(video: &Path, times: &[f64]) -> Result<Vec<Vec<u8>>, VideoError> {
    let failed = |message: String| VideoError::Failed {
        tool: "ffmpeg",
        video: video.display().to_string(),
        message,
    };
    let Some(&first) = times.first() else {
        return Ok(Vec::new());
    };
    let dir = tempfile::tempdir().map_err(|e| failed(e.to_string()))?;
    // ffprobe prints timestamps to the microsecond; frames are at least a millisecond apart.
    let select = times
        .iter()
        .map(|t| format!("lt(abs(t-{t})\\,0.0001)"))
        .collect::<Vec<_>>()
        .join("+");
    let filter = format!("select='{select}'");
    let seek = format!("{}", (first - 1.0).max(0.0));
    let count = times.len().to_string();
    let pattern = dir.path().join("%06d.png");
    run(
        "ffmpeg",
        video,
        &[
            "-v".as_ref(),
            "error".as_ref(),
            "-nostdin".as_ref(),
            // Seek near the first frame wanted, keeping the file's own timestamps for `select`.
            "-ss".as_ref(),
            seek.as_ref(),
            "-copyts".as_ref(),
            "-i".as_ref(),
            video.as_os_str(),
            "-vf".as_ref(),
            filter.as_ref(),
            "-fps_mode".as_ref(),
            "passthrough".as_ref(),
            "-frames:v".as_ref(),
            count.as_ref(),
            pattern.as_os_str(),
        ],
    )?;
    read_numbered_pngs(dir.path(), times.len()).map_err(|got| {
        failed(format!(
            "decoded {got} of the {} frames asked for (at {times:?} s)",
            times.len()
        ))
    })
}
