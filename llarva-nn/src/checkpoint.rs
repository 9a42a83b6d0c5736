//! Checkpoint files: atomic writes (a temporary file, fsync, a rename), checkpoint folders
//! committed in one rename and recovered after a kill, and safetensors read one tensor at a
//! time with every value checked. The formats of a model's own folder (its config, adapters
//! in PEFT's layout) are the model crates'.
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use serde::Serialize;

use crate::error::{NnError, Result};

/// Writes `bytes` to `path` through a temporary file in the same folder and a rename, so a
/// reader never sees a half-written file.
///
/// ```
/// let dir = tempfile::tempdir()?;
/// let path = dir.path().join("a.txt");
/// llarva_nn::write_atomic(&path, b"hello")?;
/// assert_eq!(std::fs::read(&path)?, b"hello");
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
///
/// # Errors
/// [`NnError::Io`] naming the file.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    use std::io::Write;
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = path.with_file_name(format!(".{name}.tmp-{}", std::process::id()));
    let write = || -> std::io::Result<()> {
        let mut file = std::fs::File::create(&tmp)?;
        file.write_all(bytes)?;
        file.sync_all()?;
        std::fs::rename(&tmp, path)
    };
    write().map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        NnError::io(path, e)
    })
}

/// A test hook for crash-consistency tests: with `LLARVA_TEST_ABORT_AT=<point>:<n>` in the
/// environment, the process aborts (as a `kill -9` would stop it: no destructor, no flush) the
/// n-th time it reaches `point`. Without the variable it does nothing.
#[doc(hidden)]
pub fn crash_point(point: &str) {
    use std::collections::HashMap;
    use std::sync::{Mutex, OnceLock};
    static TARGET: OnceLock<Option<(String, usize)>> = OnceLock::new();
    static SEEN: OnceLock<Mutex<HashMap<String, usize>>> = OnceLock::new();
    let target = TARGET.get_or_init(|| {
        let text = std::env::var("LLARVA_TEST_ABORT_AT").ok()?;
        let (name, n) = text.rsplit_once(':').unwrap_or((text.as_str(), "1"));
        Some((name.to_owned(), n.parse().unwrap_or(1)))
    });
    let Some((name, n)) = target else {
        return;
    };
    if name != point {
        return;
    }
    let seen = SEEN.get_or_init(|| Mutex::new(HashMap::new()));
    let mut seen = seen
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let count = seen.entry(point.to_owned()).or_insert(0);
    *count += 1;
    if *count == *n {
        std::process::abort();
    }
}

/// Flushes a folder's entries (the names of files created or renamed in it) to disk.
fn sync_dir(dir: &Path) -> Result<()> {
    #[cfg(unix)]
    std::fs::File::open(dir)
        .and_then(|f| f.sync_all())
        .map_err(|e| NnError::io(dir, e))?;
    #[cfg(not(unix))]
    let _ = dir;
    Ok(())
}

/// `dir`'s sibling `.<name>.<suffix>`.
pub fn sibling(dir: &Path, suffix: &str) -> PathBuf {
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "checkpoint".into());
    dir.with_file_name(format!(".{name}.{suffix}"))
}

/// Puts the previous checkpoint back where a commit interrupted between its two renames
/// left none: when `dir` is missing and its `.<name>.old` sibling is there, that sibling is
/// renamed to `dir`. Returns whether it did. `llarva_model::resume_training` and every commit
/// call it first.
///
/// # Errors
/// [`NnError::Io`] naming the folder.
pub fn recover_checkpoint(dir: &Path) -> Result<bool> {
    let old = sibling(dir, "old");
    if dir.exists() || !old.is_dir() {
        return Ok(false);
    }
    std::fs::rename(&old, dir).map_err(|e| NnError::io(dir, e))?;
    if let Some(parent) = dir.parent() {
        sync_dir(parent)?;
    }
    Ok(true)
}

/// Replaces the checkpoint folder `dir` with the complete folder `staging` (every file in it
/// written and synced): the previous checkpoint is renamed aside, the new one renamed into
/// place, and the previous one removed. A kill at any point leaves either `dir` complete, or
/// no `dir` and the previous checkpoint beside it, which [`recover_checkpoint`] puts back.
pub fn commit_dir(staging: &Path, dir: &Path) -> Result<()> {
    sync_dir(staging)?;
    crash_point("checkpoint-staged");
    recover_checkpoint(dir)?;
    let old = sibling(dir, "old");
    let parent = dir.parent().unwrap_or(Path::new("."));
    if dir.exists() {
        if old.exists() {
            std::fs::remove_dir_all(&old).map_err(|e| NnError::io(&old, e))?;
        }
        std::fs::rename(dir, &old).map_err(|e| NnError::io(dir, e))?;
        sync_dir(parent)?;
        crash_point("checkpoint-old-moved");
    }
    std::fs::rename(staging, dir).map_err(|e| NnError::io(dir, e))?;
    sync_dir(parent)?;
    crash_point("checkpoint-new-moved");
    if old.exists() {
        std::fs::remove_dir_all(&old).map_err(|e| NnError::io(&old, e))?;
    }
    crash_point("checkpoint-old-removed");
    Ok(())
}

/// `tensors` as the bytes of a safetensors file (for [`write_atomic`] to `path`).
///
/// # Errors
/// [`NnError::Io`] naming `path` when a tensor cannot be serialised.
pub fn safetensors_bytes(tensors: &BTreeMap<String, Tensor>, path: &Path) -> Result<Vec<u8>> {
    let contiguous: Vec<(String, Tensor)> = tensors
        .iter()
        .map(|(k, v)| Ok((k.clone(), v.contiguous()?)))
        .collect::<Result<_>>()?;
    safetensors::serialize(contiguous.iter().map(|(k, v)| (k.as_str(), v)), None).map_err(|e| {
        NnError::io(
            path,
            std::io::Error::new(std::io::ErrorKind::InvalidData, e.to_string()),
        )
    })
}

/// Writes `value` as pretty JSON to `path`, atomically ([`write_atomic`]).
///
/// # Errors
/// [`NnError::Json`] or [`NnError::Io`] naming `path`.
pub fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    let text = serde_json::to_string_pretty(value).map_err(|source| NnError::Json {
        path: path.to_path_buf(),
        source,
    })?;
    write_atomic(path, text.as_bytes())
}

/// The precision a loaded model holds its weight matrices in.
///
/// ```
/// use llarva_nn::Precision;
/// // A model whose weight files take 14 GB (a 7B model in f16) keeps its matrices in f16.
/// assert_eq!(Precision::Auto.half_for(14_000_000_000, false), true);
/// assert_eq!(Precision::Auto.half_for(23_000_000, false), false);
/// // Training always reads f32.
/// assert_eq!(Precision::F16.half_for(14_000_000_000, true), false);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Precision {
    /// f32, unless the weight files take more than [`Precision::AUTO_HALF_BYTES`]: then
    /// [`Precision::F16`], so that a 7B model fits a 16 GB machine (the default).
    #[default]
    Auto,
    /// Every weight in f32: exact, 4 bytes a parameter.
    F32,
    /// Weight matrices (the Linears and the token embeddings) in f16, 2 bytes a parameter;
    /// vectors, convolution kernels and position tables in f32. A product with an f16 matrix
    /// rounds its input to f16 and accumulates in f32 (about 1e-3 relative error). bf16
    /// files are converted (f16 holds every bf16 weight of magnitude up to 65 504 to more
    /// bits). For inference: a trainable load reads f32 whatever this says.
    F16,
}

impl Precision {
    /// Above this many bytes of weight files, [`Precision::Auto`] keeps matrices in f16.
    pub const AUTO_HALF_BYTES: u64 = 2 << 30;

    /// Whether a model of `file_bytes` bytes of weight files is held in f16 (never for a
    /// `trainable` load).
    pub fn half_for(self, file_bytes: u64, trainable: bool) -> bool {
        !trainable
            && match self {
                Precision::Auto => file_bytes > Precision::AUTO_HALF_BYTES,
                Precision::F32 => false,
                Precision::F16 => true,
            }
    }
}

fn invalid_data(path: &Path, message: impl std::fmt::Display) -> NnError {
    NnError::io(
        path,
        std::io::Error::new(std::io::ErrorKind::InvalidData, message.to_string()),
    )
}

/// Calls `each` with every tensor of a safetensors file, read one at a time: the file is
/// never held whole in memory (the workspace forbids the `unsafe` of an mmap), so loading a
/// model takes its weights' memory and one tensor more.
/// A safetensors header's entries in file order, refusing a name given twice (a JSON map
/// would keep the last silently).
struct UniqueEntries(Vec<(String, serde_json::Value)>);

impl<'de> serde::Deserialize<'de> for UniqueEntries {
    fn deserialize<D: serde::Deserializer<'de>>(de: D) -> std::result::Result<Self, D::Error> {
        struct Entries;
        impl<'de> serde::de::Visitor<'de> for Entries {
            type Value = UniqueEntries;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a JSON object of tensor entries")
            }
            fn visit_map<M: serde::de::MapAccess<'de>>(
                self,
                mut map: M,
            ) -> std::result::Result<UniqueEntries, M::Error> {
                let mut names = std::collections::BTreeSet::new();
                let mut entries = Vec::new();
                while let Some((name, value)) = map.next_entry::<String, serde_json::Value>()? {
                    if !names.insert(name.clone()) {
                        return Err(serde::de::Error::custom(format!(
                            "the tensor name `{name}` is given twice"
                        )));
                    }
                    entries.push((name, value));
                }
                Ok(UniqueEntries(entries))
            }
        }
        de.deserialize_map(Entries)
    }
}

fn read_safetensors_each(
    path: &Path,
    device: &Device,
    mut each: impl FnMut(String, Tensor) -> Result<()>,
) -> Result<()> {
    use std::io::{Read, Seek, SeekFrom};
    let io = |e| NnError::io(path, e);
    // A FIFO would block the open and a device stream forever: regular files only.
    crate::regular_file(path)?;
    let mut file = std::fs::File::open(path).map_err(io)?;
    let file_len = file.metadata().map_err(io)?.len();
    let mut len = [0u8; 8];
    file.read_exact(&mut len)
        .map_err(|_| invalid_data(path, "not a safetensors file (shorter than its header)"))?;
    let header_len = u64::from_le_bytes(len);
    if header_len > 100_000_000 || 8 + header_len > file_len {
        return Err(invalid_data(
            path,
            format!(
                "not a safetensors file (a header of {header_len} bytes in a file of {file_len})"
            ),
        ));
    }
    let mut header = vec![0u8; header_len as usize];
    file.read_exact(&mut header).map_err(io)?;
    // Read as a list of entries, not a map: a name given twice is refused, not overwritten.
    let header: UniqueEntries = serde_json::from_slice(&header).map_err(|e| {
        let why = format!("the safetensors header is not valid JSON, one entry per tensor: {e}");
        invalid_data(path, why)
    })?;
    let header = header.0;
    let data_start = 8 + header_len;
    let mut infos = header
        .into_iter()
        .filter(|(name, _)| name != "__metadata__")
        .map(|(name, value)| {
            serde_json::from_value::<safetensors::tensor::TensorInfo>(value)
                .map(|info| (name.clone(), info))
                .map_err(|e| invalid_data(path, format!("tensor `{name}` in the header: {e}")))
        })
        .collect::<Result<Vec<_>>>()?;
    infos.sort_by_key(|(_, info)| info.data_offsets);
    // Each tensor's bytes are its own: two that share bytes (a crafted header) are refused.
    for pair in infos.windows(2) {
        let ((a, first), (b, second)) = (&pair[0], &pair[1]);
        if second.data_offsets.0 < first.data_offsets.1 {
            return Err(invalid_data(
                path,
                format!(
                    "tensors `{a}` (bytes {}..{}) and `{b}` (bytes {}..{}) overlap",
                    first.data_offsets.0,
                    first.data_offsets.1,
                    second.data_offsets.0,
                    second.data_offsets.1
                ),
            ));
        }
    }
    for (name, info) in infos {
        let dtype = candle_core::DType::try_from(info.dtype)
            .map_err(|e| invalid_data(path, format!("tensor `{name}`: {e}")))?;
        let (begin, end) = info.data_offsets;
        let expected = info.shape.iter().product::<usize>() * dtype.size_in_bytes();
        if end < begin || end - begin != expected || data_start + end as u64 > file_len {
            return Err(invalid_data(
                path,
                format!(
                    "tensor `{name}` ({:?} {:?}) has bytes {begin}..{end}, which do not fit its \
                     shape or the file (truncated?)",
                    info.dtype, info.shape
                ),
            ));
        }
        file.seek(SeekFrom::Start(data_start + begin as u64))
            .map_err(io)?;
        let mut bytes = vec![0u8; expected];
        file.read_exact(&mut bytes).map_err(io)?;
        each(
            name,
            Tensor::from_raw_buffer(&bytes, dtype, &info.shape, device)?,
        )?;
    }
    Ok(())
}

/// Reads a safetensors file one tensor at a time, every tensor as f32 and checked to be
/// finite.
///
/// # Errors
/// [`NnError::Io`] naming the file (and the tensor, for NaN or infinite values).
pub fn read_safetensors(path: &Path, device: &Device) -> Result<BTreeMap<String, Tensor>> {
    let mut out = BTreeMap::new();
    read_safetensors_each(path, device, |name, tensor| {
        let tensor = checked(path, &name, tensor, false)?;
        out.insert(name, tensor);
        Ok(())
    })?;
    Ok(out)
}

/// Reads a weights file: safetensors, or a PyTorch `.bin`/`.pt`/`.pth` archive through
/// candle's pickle reader, which rebuilds the tensors and executes nothing, once
/// [`crate::check_pickle`] has found its objects within their depth and size caps. Every
/// tensor is f32 and checked to be finite.
///
/// # Errors
/// [`NnError::Io`] naming the file.
pub fn read_weights(path: &Path, device: &Device) -> Result<BTreeMap<String, Tensor>> {
    read_weights_in(path, device, false)
}

/// [`read_weights`], with the matrices (rank-2 tensors) in f16 when `half`
/// ([`Precision::F16`]).
pub fn read_weights_in(
    path: &Path,
    device: &Device,
    half: bool,
) -> Result<BTreeMap<String, Tensor>> {
    let mut out = BTreeMap::new();
    let mut keep = |name: String, tensor: Tensor| -> Result<()> {
        let tensor = checked(path, &name, tensor, half)?;
        out.insert(name, tensor);
        Ok(())
    };
    let pickle = path
        .extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| matches!(e, "bin" | "pt" | "pth"));
    if !pickle {
        read_safetensors_each(path, device, keep)?;
        return Ok(out);
    }
    crate::regular_file(path)?;
    // candle's reader recurses on nesting and trusts lengths: its input is dry-run first.
    crate::check_pickle(path)?;
    let tensors = candle_core::pickle::read_all(path).map_err(|e| {
        invalid_data(
            path,
            format!("not a PyTorch weights archive this reader can take ({e}); convert it to safetensors"),
        )
    })?;
    for (name, tensor) in tensors {
        keep(name, tensor.to_device(device)?)?;
    }
    Ok(out)
}

/// The sum of the sizes of `files` in bytes (what [`Precision::Auto`] decides on).
pub fn files_bytes(files: &[PathBuf]) -> Result<u64> {
    files.iter().try_fold(0, |sum, f| {
        Ok(sum + std::fs::metadata(f).map_err(|e| NnError::io(f, e))?.len())
    })
}

/// `tensor` in the dtype it is kept in (f16 for a matrix when `half`, else f32), checked to
/// be finite: a NaN or an infinity would only show up as garbage answers.
fn checked(path: &Path, name: &str, tensor: Tensor, half: bool) -> Result<Tensor> {
    let dtype = if half && tensor.rank() == 2 {
        candle_core::DType::F16
    } else {
        candle_core::DType::F32
    };
    let tensor = tensor.to_dtype(dtype)?;
    let finite = tensor
        .flatten_all()?
        .to_dtype(candle_core::DType::F32)?
        .to_vec1::<f32>()?
        .iter()
        .all(|x| x.is_finite());
    if !finite {
        let what = if dtype == candle_core::DType::F16 {
            "NaN or infinite values (in f16: a value beyond 65 504 overflows; load it in f32)"
        } else {
            "NaN or infinite values; the file is corrupt"
        };
        return Err(invalid_data(path, format!("tensor `{name}` holds {what}")));
    }
    Ok(tensor)
}

/// The files of `dir` whose names start with `prefix` and end with `suffix`, unsorted.
fn files_named(dir: &Path, prefix: &str, suffix: &str) -> Result<Vec<PathBuf>> {
    Ok(std::fs::read_dir(dir)
        .map_err(|e| NnError::io(dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with(prefix) && n.ends_with(suffix))
        })
        .collect())
}

/// `model.safetensors`, or every `model-*.safetensors` shard, sorted; without those,
/// `pytorch_model.bin` or its `pytorch_model-*.bin` shards. Each is a regular file inside
/// `dir` ([`crate::inside_folder`], [`crate::regular_file`]).
///
/// # Errors
/// [`NnError::Io`] when the folder holds none; [`NnError::LeavesFolder`] or
/// [`NnError::NotAFile`] naming a weights file that leads out of the folder or is not a file.
pub fn weight_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let confined = |files: Vec<PathBuf>| -> Result<Vec<PathBuf>> {
        for file in &files {
            let name = file.file_name().map(|n| n.to_string_lossy().into_owned());
            crate::inside_folder(dir, &name.unwrap_or_default())?;
            crate::regular_file(file)?;
        }
        Ok(files)
    };
    let single = dir.join("model.safetensors");
    if single.exists() {
        return confined(vec![single]);
    }
    let bin = dir.join("pytorch_model.bin");
    if bin.exists() {
        return confined(vec![bin]);
    }
    let mut shards = files_named(dir, "model-", ".safetensors")?;
    if shards.is_empty() {
        shards = files_named(dir, "pytorch_model-", ".bin")?;
    }
    shards.sort();
    let shards = confined(shards)?;
    if shards.is_empty() {
        return Err(NnError::io(
            &single,
            std::io::Error::new(
                std::io::ErrorKind::NotFound,
                "no model.safetensors, model-*.safetensors shards or pytorch_model*.bin in the \
                 folder",
            ),
        ));
    }
    Ok(shards)
}
