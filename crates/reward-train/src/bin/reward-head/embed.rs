//! `reward-head embed`: the frozen backbone runs once. Each trajectory's sampled frames and its
//! instruction go through the server's `Embed` (so training sees exactly the server's
//! preprocessing and model), into chunked cache files; a rerun resumes at the first missing chunk.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use reward_server::client::{Client, ConnectArgs};
use reward_server::proto::{EmbedRequest, Image, InfoRequest, image::Data};
use reward_server::trajectory::distinct_indices;
use reward_train::roboreward::cache::{self, CacheMeta, CachedTrajectory, Record, chunk_path};
use reward_train::roboreward::manifest::{Entry, FrameSource, Manifest, RewardMap};
use reward_train::roboreward::video;
use reward_train::rpc::{self, RpcError};
use tokio::sync::Semaphore;

use crate::Frames;

/// `reward-head embed` arguments.
#[derive(Args, Debug)]
pub struct EmbedArgs {
    /// The dataset manifest (JSONL, one trajectory a line)
    manifest: PathBuf,
    #[command(flatten)]
    connect: ConnectArgs,
    /// The cache folder to write (or resume)
    #[arg(long)]
    out: PathBuf,
    /// Frames to keep per trajectory: a number (sampled uniformly) or "all" (needed to train
    /// heads with several frame counts from one cache)
    #[arg(long, default_value = "8")]
    frames: Frames,
    /// Map the manifest's scores LOW:HIGH onto [0, 1], e.g. 1:5 for a 1-5 scale
    #[arg(long, value_parser = crate::parse_reward_map)]
    reward_map: Option<RewardMap>,
    /// Trajectories per cache chunk (the unit of resuming)
    #[arg(long, default_value_t = 256)]
    chunk_size: usize,
    /// Images per Embed request (at most the server's limit)
    #[arg(long, default_value_t = 64)]
    batch: usize,
    /// Embed requests in flight at once (8 keeps a 2-core server's batcher full while the
    /// client reads the next frames)
    #[arg(long, default_value_t = 8)]
    concurrency: usize,
}

/// Runs `embed`.
pub fn run(args: EmbedArgs) -> anyhow::Result<()> {
    // Check the whole manifest before anything is written.
    let manifest = Manifest::read(&args.manifest, args.reward_map)?;
    tokio::runtime::Runtime::new()
        .context("cannot start the async runtime")?
        .block_on(embed(args, manifest))
}

async fn embed(args: EmbedArgs, manifest: Manifest) -> anyhow::Result<()> {
    let mut client = rpc::connect(&args.connect).await?;
    let info = client
        .info(InfoRequest {})
        .await
        .map_err(|s| RpcError::status("Info", s))?
        .into_inner();
    let batch = args
        .batch
        .clamp(1, info.max_images_per_request.max(1) as usize);
    let meta = CacheMeta {
        format: cache::FORMAT.into(),
        manifest: args.manifest.display().to_string(),
        manifest_sha256: manifest.sha256.clone(),
        clip_fingerprint: info.model_fingerprint.clone(),
        embedding_dim: info.embedding_dim as usize,
        frames: args.frames.0,
        trajectories: manifest.entries.len(),
        chunk_size: args.chunk_size.max(1),
        reward_map: args.reward_map,
    };
    let out = &args.out;
    match CacheMeta::read(out)? {
        Some(old) if old == meta => {}
        Some(old) => bail!(
            "{} is a cache of another run ({}); use another --out or delete it",
            out.display(),
            differences(&old, &meta)
        ),
        None => meta.write(out)?,
    }
    let chunks = meta.chunks();
    let done: Vec<bool> = (0..chunks).map(|k| chunk_path(out, k).exists()).collect();
    let already = done.iter().filter(|&&d| d).count();
    let bar = ProgressBar::new(manifest.entries.len() as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{bar:30} {pos}/{len} trajectories, {per_sec}, eta {eta} {msg}",
        )
        .expect("valid template"),
    );
    if already > 0 {
        bar.println(format!(
            "resuming: {already} of {chunks} chunks are already in {}",
            out.display()
        ));
    }
    let limiter = Arc::new(Semaphore::new(args.concurrency.max(1)));
    let started = Instant::now();
    let mut images = 0usize;
    for (k, entries) in manifest.entries.chunks(meta.chunk_size).enumerate() {
        if done[k] {
            bar.inc(entries.len() as u64);
            continue;
        }
        let frames = args.frames.0;
        let owned: Vec<Entry> = entries.to_vec();
        let loaded = tokio::task::spawn_blocking(move || load_frames(&owned, frames))
            .await
            .context("frame loading stopped")??;
        images += loaded.iter().map(|l| l.2.len()).sum::<usize>();
        let items = embed_chunk(&client, &limiter, entries, loaded, batch).await?;
        cache::write_chunk(out, k, &items)?;
        bar.inc(entries.len() as u64);
    }
    bar.finish_and_clear();
    let seconds = started.elapsed().as_secs_f64();
    println!(
        "embedded {} trajectories into {}: {images} frames in {seconds:.1} s ({:.0} images/s)",
        manifest.entries.len(),
        out.display(),
        images as f64 / seconds.max(1e-9)
    );
    Ok(())
}

fn differences(old: &CacheMeta, new: &CacheMeta) -> String {
    let mut d = Vec::new();
    if old.manifest_sha256 != new.manifest_sha256 {
        d.push(format!("manifest {} differs", old.manifest));
    }
    if old.clip_fingerprint != new.clip_fingerprint {
        d.push("another CLIP model".into());
    }
    if old.frames != new.frames {
        d.push(format!("--frames {} there", Frames(old.frames)));
    }
    if old.reward_map != new.reward_map {
        d.push("another --reward-map".into());
    }
    if old.chunk_size != new.chunk_size {
        d.push(format!("--chunk-size {} there", old.chunk_size));
    }
    d.join(", ")
}

/// A trajectory's frame count, the frames kept and their encoded bytes.
type Loaded = (usize, Vec<usize>, Vec<Vec<u8>>);

/// Reads the frames to embed of each entry (decoding videos with ffmpeg).
fn load_frames(entries: &[Entry], frames: usize) -> anyhow::Result<Vec<Loaded>> {
    entries
        .iter()
        .map(|e| {
            let context = || format!("trajectory on line {}", e.line);
            match &e.source {
                FrameSource::Frames(paths) => {
                    let keep = distinct_indices(paths.len(), frames);
                    let bytes = keep
                        .iter()
                        .map(|&i| read(&paths[i]))
                        .collect::<anyhow::Result<Vec<_>>>()
                        .with_context(context)?;
                    Ok((paths.len(), keep, bytes))
                }
                FrameSource::Video(path) => {
                    let total = video::frame_count(path).with_context(context)?;
                    let keep = distinct_indices(total, frames);
                    let bytes = video::decode_frames(path, &keep).with_context(context)?;
                    Ok((total, keep, bytes))
                }
                FrameSource::VideoSpan(path, span) => {
                    let times = video::frame_times(path, Some(*span)).with_context(context)?;
                    let keep = distinct_indices(times.len(), frames);
                    let at: Vec<f64> = keep.iter().map(|&i| times[i]).collect();
                    let bytes = video::decode_at(path, &at).with_context(context)?;
                    Ok((times.len(), keep, bytes))
                }
            }
        })
        .collect()
}

fn read(path: &Path) -> anyhow::Result<Vec<u8>> {
    std::fs::read(path).with_context(|| format!("cannot read frame {}", path.display()))
}

/// Embeds one chunk's frames (in requests of `batch`, several in flight) and instructions.
async fn embed_chunk(
    client: &Client,
    limiter: &Arc<Semaphore>,
    entries: &[Entry],
    mut loaded: Vec<Loaded>,
    batch: usize,
) -> anyhow::Result<Vec<CachedTrajectory>> {
    let mut owners = Vec::new();
    let mut all = Vec::new();
    for (t, (_, _, frames)) in loaded.iter_mut().enumerate() {
        for f in std::mem::take(frames) {
            owners.push(t);
            all.push(Image {
                data: Some(Data::Encoded(f)),
            });
        }
    }
    let mut tasks = tokio::task::JoinSet::new();
    let mut rest = all;
    let mut offset = 0;
    while !rest.is_empty() {
        let tail = rest.split_off(batch.min(rest.len()));
        let images = std::mem::replace(&mut rest, tail);
        let n = images.len();
        let mut client = client.clone();
        let permit = limiter.clone().acquire_owned().await?;
        tasks.spawn(async move {
            let _permit = permit;
            let r = client
                .embed(EmbedRequest {
                    images,
                    texts: Vec::new(),
                })
                .await;
            (offset, r)
        });
        offset += n;
    }
    let mut texts: Vec<String> = entries.iter().map(|e| e.instruction.clone()).collect();
    texts.sort();
    texts.dedup();
    let text_rows = client
        .clone()
        .embed(EmbedRequest {
            images: Vec::new(),
            texts: texts.clone(),
        })
        .await
        .map_err(|s| RpcError::status("Embed", s))
        .context("embedding instructions failed")?
        .into_inner()
        .texts;
    let mut rows: Vec<Vec<f32>> = vec![Vec::new(); owners.len()];
    while let Some(done) = tasks.join_next().await {
        let (offset, r) = done?;
        let resp = r.map_err(|s| {
            let line = entries[owners[offset]].line;
            anyhow::Error::new(RpcError::status("Embed", s)).context(format!(
                "embedding frames failed near the trajectory on line {line}"
            ))
        })?;
        for (i, e) in resp.into_inner().images.into_iter().enumerate() {
            rows[offset + i] = e.values;
        }
    }
    let mut rows = rows.into_iter();
    Ok(entries
        .iter()
        .zip(loaded)
        .map(|(e, (total, keep, _))| {
            let text = texts
                .binary_search(&e.instruction)
                .expect("every instruction");
            CachedTrajectory {
                frames: rows.by_ref().take(keep.len()).collect(),
                instruction: text_rows[text].values.clone(),
                record: Record {
                    line: e.line,
                    instruction: e.instruction.clone(),
                    reward: e.reward,
                    success: e.success,
                    dataset: e.dataset.clone(),
                    split: e.split,
                    total_frames: total,
                    frame_indices: keep,
                },
            }
        })
        .collect())
}
