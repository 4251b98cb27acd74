//! Finding and loading the ONNX Runtime shared library.
//!
//! `ort` is built with `load-dynamic`: its default build downloads binaries at build time, which
//! fails on offline machines. The library comes instead from the PyPI wheel `onnxruntime`, found
//! in this order: an explicit path (`--ort-lib`), `ORT_DYLIB_PATH`, the project's own virtualenv
//! (`.venv` in the working directory or above the executable; with `--device auto` first
//! `.venv-gpu` where an NVIDIA GPU is present and `.venv-openvino` on x86-64), then the
//! `onnxruntime` package of the `python3` on PATH. Nothing found is an error that says how to install it, never a panic.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use crate::error::StartupError;

const INSTALL_HINT: &str = "install it with `make venv` (or `python3 -m venv .venv && .venv/bin/pip install onnxruntime`), \
     or point --ort-lib / ORT_DYLIB_PATH at libonnxruntime.so";

/// Finds the ONNX Runtime library, trying `explicit`, `ORT_DYLIB_PATH`, then the virtualenvs
/// named `venvs` (each in the working directory and above the executable), in order.
fn locate_in(explicit: Option<&Path>, venvs: &[&str]) -> Result<PathBuf, StartupError> {
    if let Some(path) = explicit {
        return existing(path, "--ort-lib");
    }
    if let Some(path) = std::env::var_os("ORT_DYLIB_PATH").filter(|p| !p.is_empty()) {
        return existing(Path::new(&path), "ORT_DYLIB_PATH");
    }
    for venv in venv_candidates(venvs) {
        if let Some(lib) = in_virtualenv(&venv) {
            return Ok(lib);
        }
    }
    if let Some(lib) = from_python() {
        return Ok(lib);
    }
    Err(StartupError::Runtime(format!(
        "ONNX Runtime library not found; {INSTALL_HINT}"
    )))
}

fn existing(path: &Path, source: &str) -> Result<PathBuf, StartupError> {
    if path.is_file() {
        Ok(path.to_path_buf())
    } else {
        Err(StartupError::Runtime(format!(
            "ONNX Runtime library {} (from {source}) does not exist; {INSTALL_HINT}",
            path.display()
        )))
    }
}

/// Each of `names` in the working directory and in each ancestor of the executable, then
/// `$VIRTUAL_ENV`.
fn venv_candidates(names: &[&str]) -> Vec<PathBuf> {
    let exe = std::env::current_exe().ok();
    let mut out = Vec::new();
    for name in names {
        out.push(PathBuf::from(name));
        if let Some(exe) = &exe {
            out.extend(exe.ancestors().skip(1).map(|d| d.join(name)));
        }
    }
    if let Some(v) = std::env::var_os("VIRTUAL_ENV") {
        out.push(PathBuf::from(v));
    }
    out
}

/// `lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so*` inside a virtualenv (the
/// fully versioned file first), e.g. the OpenVINO tests' `.venv-openvino`.
pub fn in_virtualenv(venv: &Path) -> Option<PathBuf> {
    let lib = std::fs::read_dir(venv.join("lib")).ok()?;
    lib.filter_map(Result::ok)
        .filter(|e| e.file_name().to_string_lossy().starts_with("python"))
        .find_map(|e| in_package(&e.path().join("site-packages").join("onnxruntime")))
}

/// The shared library inside an `onnxruntime` package directory.
fn in_package(package: &Path) -> Option<PathBuf> {
    let mut libs: Vec<PathBuf> = std::fs::read_dir(package.join("capi"))
        .ok()?
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("libonnxruntime.so") || n == "libonnxruntime.dylib")
        })
        .collect();
    // Prefer the fully versioned file (libonnxruntime.so.1.31.1) over any link to it.
    libs.sort_by_key(|p| std::cmp::Reverse(p.as_os_str().len()));
    libs.into_iter().next()
}

fn from_python() -> Option<PathBuf> {
    let out = Command::new("python3")
        .args([
            "-c",
            "import os, onnxruntime; print(os.path.dirname(onnxruntime.__file__))",
        ])
        .output()
        .ok()?;
    if !out.status.success() {
        return None;
    }
    let dir = String::from_utf8(out.stdout).ok()?;
    in_package(Path::new(dir.trim()))
}

static ENVIRONMENT: OnceLock<Result<ort::environment::Environment, String>> = OnceLock::new();

/// Loads the library (once per process) and returns the shared ONNX Runtime environment.
///
/// Later calls return the first environment whatever path they pass: a process holds one runtime.
pub fn environment(explicit: Option<&Path>) -> Result<ort::environment::Environment, StartupError> {
    environment_in(explicit, &[".venv"])
}

/// [`environment`], looking for the library in the virtualenvs `venvs` in order (for `--device
/// auto`: [`crate::onnx::device::library_venvs`]).
pub(crate) fn environment_in(
    explicit: Option<&Path>,
    venvs: &[&str],
) -> Result<ort::environment::Environment, StartupError> {
    ENVIRONMENT
        .get_or_init(|| {
            let path = locate_in(explicit, venvs).map_err(|e| e.to_string())?;
            let builder = ort::init_from(&path)
                .map_err(|e| format!("cannot load ONNX Runtime from {}: {e}", path.display()))?;
            let env = builder
                .with_name("reward-server")
                .build()
                .map_err(|e| format!("cannot start ONNX Runtime from {}: {e}", path.display()))?;
            tracing::info!(library = %path.display(), "ONNX Runtime loaded");
            Ok(env)
        })
        .clone()
        .map_err(StartupError::Runtime)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn explicit_missing_path_is_a_clear_error() {
        let err = locate_in(Some(Path::new("no/such/libonnxruntime.so")), &[".venv"]).unwrap_err();
        let msg = err.to_string();
        assert!(
            msg.contains("no/such/libonnxruntime.so") && msg.contains("--ort-lib"),
            "{msg}"
        );
        assert!(msg.contains("pip install onnxruntime"), "{msg}");
    }

    #[test]
    fn finds_the_library_inside_a_virtualenv_layout() {
        let dir = tempfile::tempdir().unwrap();
        let capi = dir
            .path()
            .join("lib/python3.11/site-packages/onnxruntime/capi");
        std::fs::create_dir_all(&capi).unwrap();
        std::fs::write(capi.join("libonnxruntime.so.1.31.1"), b"").unwrap();
        std::fs::write(capi.join("libonnxruntime_providers_shared.so"), b"").unwrap();
        let found = in_virtualenv(dir.path()).unwrap();
        assert_eq!(found, capi.join("libonnxruntime.so.1.31.1"));
        assert!(in_virtualenv(&dir.path().join("nothing")).is_none());
    }
}
