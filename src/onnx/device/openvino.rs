//! Everything OpenVINO-specific: the precision it runs in, its compiled-model cache folder and
//! whether its libraries can read that cache back, and which hardware bf16 the CPU has (where
//! its bf16 pays). Provider choice itself is the parent module's.

use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::Once;

use super::{Provider, ProviderOptions};

/// Why the folder of `--openvino-cache-dir` cannot be used.
#[derive(Debug, thiserror::Error)]
pub(crate) enum CacheDirError {
    /// Something other than a folder is at the path.
    #[error("--openvino-cache-dir {}: not a folder", path.display())]
    NotAFolder {
        /// The path as given.
        path: PathBuf,
    },
    /// The folder does not exist and cannot be made.
    #[error("--openvino-cache-dir {}: cannot create the folder: {source}", path.display())]
    Create {
        /// The path as given.
        path: PathBuf,
        /// What the file system said.
        source: std::io::Error,
    },
    /// The folder exists but no file can be written in it.
    #[error("--openvino-cache-dir {}: cannot write in the folder: {source}", path.display())]
    NotWritable {
        /// The path as given.
        path: PathBuf,
        /// What the file system said.
        source: std::io::Error,
    },
}

/// Makes `dir` ready for OpenVINO's model cache: creates it (and its parents) when missing, and
/// checks that a file can be written there. OpenVINO itself would create a missing folder, but on
/// a path it cannot use (a file, a read-only folder) it fails the model's compilation with a
/// multi-line exception that names neither the flag nor the folder.
pub(crate) fn prepare_cache_dir(dir: &Path) -> Result<(), CacheDirError> {
    let path = || dir.to_path_buf();
    if std::fs::metadata(dir).is_ok_and(|m| !m.is_dir()) {
        return Err(CacheDirError::NotAFolder { path: path() });
    }
    std::fs::create_dir_all(dir).map_err(|source| CacheDirError::Create {
        path: path(),
        source,
    })?;
    // Another server sharing the folder may remove a probe of the same name (the same process
    // id in another container): that is no failure to write.
    let probe = dir.join(format!(".reward-server-write-check-{}", std::process::id()));
    std::fs::write(&probe, b"")
        .and_then(|()| match std::fs::remove_file(&probe) {
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
            removed => removed,
        })
        .map_err(|source| CacheDirError::NotWritable {
            path: path(),
            source,
        })
}

/// Whether the OpenVINO libraries this process loaded can read a cached CPU model back: OpenVINO's
/// CPU plugin rebuilds a cached model through the IR frontend (`libopenvino_ir_frontend.so`), which
/// the `onnxruntime-openvino` wheel does not ship; without it every load of a cached model fails,
/// and OpenVINO silently deletes the blob, compiles again and writes it anew. `None` where that
/// cannot be told (no `/proc/self/maps`, OpenVINO not loaded).
fn openvino_reads_cached_cpu_models() -> Option<bool> {
    let maps = std::fs::read_to_string("/proc/self/maps").ok()?;
    let lib = maps
        .lines()
        .filter_map(|l| l.split_whitespace().nth(5))
        .map(Path::new)
        .find(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("libopenvino.so"))
        })?;
    let dir = std::fs::read_dir(lib.parent()?).ok()?;
    Some(dir.flatten().any(|entry| {
        entry
            .file_name()
            .to_str()
            .is_some_and(|n| n.starts_with("libopenvino_ir_frontend.so"))
    }))
}

/// Said once per process: a cache folder on OpenVINO's CPU device whose libraries cannot read the
/// cached models back.
pub(super) fn warn_if_cache_is_write_only(provider: &Provider, options: &ProviderOptions) {
    static ONCE: Once = Once::new();
    let on_cpu = matches!(provider, Provider::OpenVino { device_type } if device_type == "CPU");
    let Some(dir) = options.openvino_cache_dir.as_deref().filter(|_| on_cpu) else {
        return;
    };
    // Looked at once (both towers register the same provider with the same folder).
    ONCE.call_once(|| {
        if openvino_reads_cached_cpu_models() == Some(false) {
            tracing::warn!(
                cache_dir = %dir.display(),
                "--openvino-cache-dir saves no start-up time on openvino:CPU with these libraries: the loaded libopenvino.so has no IR frontend beside it (libopenvino_ir_frontend.so; the onnxruntime-openvino wheel ships none), which OpenVINO's CPU plugin needs to read a cached model back, so every start compiles the towers again and rewrites their blobs"
            );
        }
    });
}

/// The arithmetic OpenVINO runs the graphs in (the graphs themselves stay fp32).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OpenVinoPrecision {
    /// float32 everywhere.
    Fp32,
    /// float16 (GPUs and NPUs).
    Fp16,
    /// bfloat16 matrix arithmetic (CPUs with AMX or AVX-512 BF16); about 2x fp32 on this
    /// project's Sapphire Rapids machine at the same zero-shot accuracy.
    Bf16,
    /// The model's own precision, no lowering at all.
    Accuracy,
}

impl OpenVinoPrecision {
    /// The value of the provider's `precision` option (bf16 has none; see [`Provider::OpenVino`]).
    pub(super) fn ort_value(self) -> &'static str {
        match self {
            Self::Fp32 => "FP32",
            Self::Fp16 => "FP16",
            Self::Bf16 => "BF16",
            Self::Accuracy => "ACCURACY",
        }
    }
}

impl fmt::Display for OpenVinoPrecision {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Fp32 => "fp32",
            Self::Fp16 => "fp16",
            Self::Bf16 => "bf16",
            Self::Accuracy => "accuracy",
        })
    }
}

impl FromStr for OpenVinoPrecision {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "fp32" | "f32" => Ok(Self::Fp32),
            "fp16" | "f16" => Ok(Self::Fp16),
            "bf16" => Ok(Self::Bf16),
            "accuracy" => Ok(Self::Accuracy),
            _ => Err(format!(
                "unknown OpenVINO precision {s:?}: use fp32, fp16, bf16 or accuracy"
            )),
        }
    }
}

/// The bf16 arithmetic a CPU has in hardware, read from `/proc/cpuinfo`'s flags.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CpuBf16 {
    /// AMX tiles (`amx_bf16`: Sapphire Rapids and later Xeons), where OpenVINO's bf16 pays most.
    Amx,
    /// AVX-512 BF16 instructions (`avx512_bf16`: Cooper Lake, AMD Zen 4 and later).
    Avx512,
    /// Neither: OpenVINO emulates bf16, far slower than fp32.
    None,
}

impl fmt::Display for CpuBf16 {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Amx => "AMX bf16",
            Self::Avx512 => "AVX-512 BF16",
            Self::None => "no hardware bf16",
        })
    }
}

/// This CPU's hardware bf16; `None` where `/proc/cpuinfo` cannot be read (not Linux).
pub fn cpu_bf16() -> Option<CpuBf16> {
    let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").ok()?;
    Some(bf16_of(&cpuinfo))
}

/// The hardware bf16 a `/proc/cpuinfo` text's flags list.
fn bf16_of(cpuinfo: &str) -> CpuBf16 {
    if flags_have(cpuinfo, "amx_bf16") {
        CpuBf16::Amx
    } else if flags_have(cpuinfo, "avx512_bf16") {
        CpuBf16::Avx512
    } else {
        CpuBf16::None
    }
}

/// Whether the first `flags` line of a `/proc/cpuinfo` text lists `flag`.
fn flags_have(cpuinfo: &str, flag: &str) -> bool {
    cpuinfo
        .lines()
        .find_map(|l| {
            l.strip_prefix("flags")
                .map(|rest| rest.trim_start_matches([' ', '\t', ':']))
        })
        .is_some_and(|flags| flags.split_whitespace().any(|f| f == flag))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn amx_is_read_from_the_flags_line_only() {
        let sapphire = "processor\t: 0\nmodel name\t: Xeon amx_bf16\nflags\t\t: fpu avx512f amx_bf16 amx_tile\n";
        assert!(flags_have(sapphire, "amx_bf16"));
        let ice_lake = "model name\t: amx_bf16 lookalike\nflags\t\t: fpu avx512f avx512_bf16x\n";
        assert!(!flags_have(ice_lake, "amx_bf16"));
        assert!(!flags_have(ice_lake, "avx512_bf16"));
        assert!(!flags_have("", "amx_bf16"));
        assert_eq!(bf16_of(sapphire), CpuBf16::Amx);
        assert_eq!(
            bf16_of("flags\t: fpu avx512f avx512_bf16\n"),
            CpuBf16::Avx512
        );
        assert_eq!(bf16_of(ice_lake), CpuBf16::None);
    }

    #[test]
    fn a_cache_dir_is_created_and_a_file_or_a_path_below_one_is_refused() {
        let root = tempfile::tempdir().unwrap();
        let nested = root.path().join("a/b");
        prepare_cache_dir(&nested).unwrap();
        assert!(nested.is_dir());
        assert_eq!(
            std::fs::read_dir(&nested).unwrap().count(),
            0,
            "the write check leaves nothing"
        );
        prepare_cache_dir(&nested).expect("an existing folder is fine");

        let file = root.path().join("file");
        std::fs::write(&file, "x").unwrap();
        let error = prepare_cache_dir(&file).unwrap_err();
        assert!(matches!(error, CacheDirError::NotAFolder { .. }), "{error}");
        assert_eq!(
            error.to_string(),
            format!("--openvino-cache-dir {}: not a folder", file.display())
        );
        let below = file.join("cache");
        let error = prepare_cache_dir(&below).unwrap_err();
        assert!(matches!(error, CacheDirError::Create { .. }), "{error}");
        assert!(
            error.to_string().starts_with(&format!(
                "--openvino-cache-dir {}: cannot create the folder: ",
                below.display()
            )),
            "{error}"
        );

        // A read-only folder (only where permissions bind: not for root).
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let read_only = root.path().join("read-only");
            std::fs::create_dir(&read_only).unwrap();
            std::fs::set_permissions(&read_only, std::fs::Permissions::from_mode(0o555)).unwrap();
            if std::fs::write(read_only.join("probe"), "").is_err() {
                let error = prepare_cache_dir(&read_only).unwrap_err();
                assert!(
                    matches!(error, CacheDirError::NotWritable { .. }),
                    "{error}"
                );
            }
        }
    }

    #[test]
    fn openvino_precisions_parse_and_bad_ones_name_the_values() {
        let parse = |s: &str| s.parse::<OpenVinoPrecision>();
        assert_eq!(parse("BF16").unwrap(), OpenVinoPrecision::Bf16);
        assert_eq!(parse("f32").unwrap(), OpenVinoPrecision::Fp32);
        assert_eq!(parse("FP16").unwrap().ort_value(), "FP16");
        assert_eq!(parse("Accuracy").unwrap().to_string(), "accuracy");
        assert!(
            parse("int8")
                .unwrap_err()
                .contains("fp32, fp16, bf16 or accuracy")
        );
    }
}
