//! Video frames through the `ffmpeg` command-line tool: count the frames, decode only the ones a
//! trajectory samples.
//!
//! ffmpeg reads every format robot datasets ship (MP4, WebM, AVI, ...) and is one package away on
//! any machine; linking its libraries would tie the build to one version of them. Frames come
//! back as PNG files in a temporary folder, which the server decodes like any other frame.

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
    let frames: Vec<Vec<u8>> = (1..=indices.len())
        .map_while(|k| std::fs::read(dir.path().join(format!("{k:06}.png"))).ok())
        .collect();
    if frames.len() != indices.len() {
        return Err(failed(format!(
            "decoded {} of the {} frames asked for (frames {:?})",
            frames.len(),
            indices.len(),
            indices
        )));
    }
    Ok(frames)
}
