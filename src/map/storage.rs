//! The big arrays of a map (its geometry's keypoints, points and descriptors): owned, or
//! borrowed from the memory-mapped tensor file, so a replica's resident memory is the pages its
//! queries touch rather than the whole map.
//!
//! The invariant that makes the mapping sound: **a version's tensor file is never changed in
//! place**. Every save writes a new file (a temporary name, then a rename: `Map::save_keeping`),
//! older files are only ever unlinked (by the retention policy), and unlinking a mapped file
//! keeps its pages valid until the last mapping goes. A file truncated or rewritten under a
//! mapping would instead show its readers changed bytes or kill them with SIGBUS: operators must
//! replace maps by writing new files (posegnn-map push, rsync's rename, the writer), never by
//! copying over a served file, or run with `Residency::Memory`.

use std::borrow::Cow;
use std::fs::File;
use std::marker::PhantomData;
use std::ops::{Deref, Range};
use std::path::Path;
use std::sync::Arc;

use half::f16;

/// Where a loaded map's big arrays live.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Residency {
    /// Borrowed from the memory-mapped tensor file: pages are read on first touch and are the
    /// kernel's to drop under memory pressure.
    #[default]
    Mapped,
    /// Copied into the process's memory at load.
    Memory,
}

impl std::str::FromStr for Residency {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "mapped" => Ok(Self::Mapped),
            "memory" => Ok(Self::Memory),
            other => Err(format!(
                "map residency '{other}': expected mapped or memory"
            )),
        }
    }
}

/// A read-only mapping of a whole tensor file.
pub struct MappedFile {
    map: memmap2::Mmap,
}

impl MappedFile {
    /// Maps `path` read-only.
    pub fn open(path: &Path) -> std::io::Result<Arc<Self>> {
        let file = File::open(path)?;
        // SAFETY: the module's invariant: map tensor files are written once under a fresh name
        // and never modified or truncated afterwards (only unlinked), so the mapped bytes stay
        // the bytes this load checks for as long as the mapping lives.
        let map = unsafe { memmap2::Mmap::map(&file)? };
        Ok(Arc::new(Self { map }))
    }

    /// The file's bytes.
    pub fn bytes(&self) -> &[u8] {
        &self.map
    }

    /// Drops this process's resident pages of the mapping; the file's pages stay in the page
    /// cache for the kernel to keep or evict. Loading reads the small tensors (the features,
    /// the messages, the search graph) through the mapping to copy them: without this, those
    /// pages would stay counted as the replica's resident memory (0.7 GB at 10^5 images).
    pub fn release_pages(&self) -> std::io::Result<()> {
        // SAFETY: the mapping is read-only and file-backed, so MADV_DONTNEED only drops page
        // table entries: nothing is lost, and the next access reads the same bytes from the
        // file (which is never changed in place, the module's invariant).
        unsafe {
            self.map
                .unchecked_advise(memmap2::UncheckedAdvice::DontNeed)
        }
    }
}

/// Element types that may be viewed straight from a file's bytes and back: `Copy`, no
/// padding, every bit pattern a valid value (as f32, f16 and i8 are), made of numbers of
/// `SCALAR` bytes each.
///
/// # Safety
/// Implementors must have no padding bytes and no invalid bit patterns.
pub unsafe trait Plain: Copy + Send + Sync + 'static {
    /// Bytes of each number the type is made of (the unit of a byte-order swap).
    const SCALAR: usize;
}
// SAFETY: plain numbers and arrays of them: no padding, every bit pattern valid.
unsafe impl Plain for f32 {
    const SCALAR: usize = 4;
}
// SAFETY: as above.
unsafe impl Plain for [f32; 2] {
    const SCALAR: usize = 4;
}
// SAFETY: as above.
unsafe impl Plain for [f32; 3] {
    const SCALAR: usize = 4;
}
// SAFETY: as above.
unsafe impl Plain for f16 {
    const SCALAR: usize = 2;
}
// SAFETY: as above.
unsafe impl Plain for i8 {
    const SCALAR: usize = 1;
}

/// An array of `T`, owned or a range of a mapped file.
pub enum Rows<T: Plain> {
    /// In the process's memory.
    Owned(Vec<T>),
    /// `len` values from byte `start` of `file` (aligned for `T`, checked by [`Rows::mapped`]).
    Mapped {
        /// The mapping, kept alive by every array that borrows from it.
        file: Arc<MappedFile>,
        /// Byte offset of the first value.
        start: usize,
        /// Values.
        len: usize,
        /// The element type.
        kind: PhantomData<T>,
    },
}

impl<T: Plain> Rows<T> {
    /// The values in bytes `range` of `file`, without a copy when the file's bytes can be
    /// viewed as `T` (aligned, a whole number of values, a little-endian machine as the files
    /// are); otherwise copied.
    pub fn mapped(file: &Arc<MappedFile>, range: Range<usize>) -> Option<Self> {
        let size = std::mem::size_of::<T>();
        let bytes = file.bytes().get(range.clone())?;
        if bytes.len() % size != 0 {
            return None;
        }
        let len = bytes.len() / size;
        if cfg!(target_endian = "little")
            && bytes.as_ptr().align_offset(std::mem::align_of::<T>()) == 0
        {
            return Some(Self::Mapped {
                file: Arc::clone(file),
                start: range.start,
                len,
                kind: PhantomData,
            });
        }
        let mut out = Vec::with_capacity(len);
        for chunk in bytes.chunks_exact(size) {
            // SAFETY: `chunk` holds `size_of::<T>()` bytes and `T: Plain` accepts any bit
            // pattern; the read is unaligned on purpose.
            out.push(unsafe { std::ptr::read_unaligned(chunk.as_ptr().cast::<T>()) });
        }
        Some(Self::Owned(out))
    }

    /// The values, owned (a mapped array is copied once); for changing a map.
    pub fn to_mut(&mut self) -> &mut Vec<T> {
        if let Self::Mapped { .. } = self {
            *self = Self::Owned(self.deref().to_vec());
        }
        match self {
            Self::Owned(v) => v,
            Self::Mapped { .. } => unreachable!("converted above"),
        }
    }

    /// True when the values are borrowed from a mapped file.
    pub fn is_mapped(&self) -> bool {
        matches!(self, Self::Mapped { .. })
    }

    /// The values as the little-endian bytes a tensor file holds: borrowed, not copied, on a
    /// little-endian machine.
    pub fn le_bytes(&self) -> Cow<'_, [u8]> {
        let values: &[T] = self;
        // SAFETY: `T: Plain` has no padding, so all size_of_val(values) bytes are initialised;
        // u8 has no alignment requirement; the borrow of `values` outlives the slice.
        let bytes = unsafe {
            std::slice::from_raw_parts(values.as_ptr().cast::<u8>(), std::mem::size_of_val(values))
        };
        if cfg!(target_endian = "little") {
            Cow::Borrowed(bytes)
        } else {
            let mut swapped = bytes.to_vec();
            for number in swapped.chunks_exact_mut(T::SCALAR) {
                number.reverse();
            }
            Cow::Owned(swapped)
        }
    }
}

/// A tensor to write into a map's file: a candle tensor (the small ones), or an array's bytes
/// borrowed as they are (the geometry: no second copy of gigabytes while saving).
pub enum Stored<'a> {
    /// A tensor.
    Tensor(candle_core::Tensor),
    /// Little-endian bytes of an array of `dtype` and `shape`.
    Bytes {
        /// Element type.
        dtype: safetensors::Dtype,
        /// Shape.
        shape: Vec<usize>,
        /// The bytes.
        bytes: Cow<'a, [u8]>,
    },
}

impl safetensors::View for &Stored<'_> {
    fn dtype(&self) -> safetensors::Dtype {
        match self {
            Stored::Tensor(t) => safetensors::View::dtype(t),
            Stored::Bytes { dtype, .. } => *dtype,
        }
    }
    fn shape(&self) -> &[usize] {
        match self {
            Stored::Tensor(t) => t.dims(),
            Stored::Bytes { shape, .. } => shape,
        }
    }
    fn data(&self) -> Cow<'_, [u8]> {
        match self {
            Stored::Tensor(t) => safetensors::View::data(t),
            Stored::Bytes { bytes, .. } => Cow::Borrowed(bytes),
        }
    }
    fn data_len(&self) -> usize {
        match self {
            Stored::Tensor(t) => safetensors::View::data_len(t),
            Stored::Bytes { bytes, .. } => bytes.len(),
        }
    }
}

/// Writes `tensors` as a safetensors file at `path`.
pub fn write(tensors: &[(String, Stored<'_>)], path: &Path) -> Result<(), candle_core::Error> {
    safetensors::serialize_to_file(tensors.iter().map(|(k, v)| (k.as_str(), v)), None, path)
        .map_err(|e| candle_core::Error::Msg(format!("safetensors: {e}")))
}

impl<T: Plain> Deref for Rows<T> {
    type Target = [T];
    fn deref(&self) -> &[T] {
        match self {
            Self::Owned(v) => v,
            Self::Mapped {
                file, start, len, ..
            } => {
                // SAFETY: `mapped` checked that bytes start..start + len * size_of::<T>() lie in
                // the file and that `start` is aligned for T; `T: Plain` makes any bytes a valid
                // value; the mapping lives as long as `file`, borrowed by `self`, and its bytes do
                // not change (the module's invariant).
                unsafe {
                    std::slice::from_raw_parts(file.bytes().as_ptr().add(*start).cast::<T>(), *len)
                }
            }
        }
    }
}

impl<T: Plain> From<Vec<T>> for Rows<T> {
    fn from(v: Vec<T>) -> Self {
        Self::Owned(v)
    }
}

impl<T: Plain> Clone for Rows<T> {
    fn clone(&self) -> Self {
        match self {
            Self::Owned(v) => Self::Owned(v.clone()),
            Self::Mapped {
                file, start, len, ..
            } => Self::Mapped {
                file: Arc::clone(file),
                start: *start,
                len: *len,
                kind: PhantomData,
            },
        }
    }
}

impl<T: Plain + PartialEq> PartialEq for Rows<T> {
    fn eq(&self, other: &Self) -> bool {
        self.deref() == other.deref()
    }
}

impl<T: Plain> std::fmt::Debug for Rows<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let kind = if self.is_mapped() { "mapped" } else { "owned" };
        write!(f, "Rows({} {kind})", self.len())
    }
}

/// Resident memory of this process, from `/proc/self/smaps_rollup`: anonymous and file-backed
/// (a mapped map's touched pages) separately, bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Resident {
    /// All resident pages.
    pub total: u64,
    /// Anonymous pages (heap, stacks).
    pub anonymous: u64,
    /// File-backed pages (mapped files, the binary).
    pub file: u64,
}

/// This process's resident memory, where the kernel reports it (Linux).
pub fn resident() -> Option<Resident> {
    let text = std::fs::read_to_string("/proc/self/smaps_rollup").ok()?;
    let field = |name: &str| {
        text.lines().find_map(|l| {
            let rest = l.strip_prefix(name)?.strip_prefix(':')?;
            rest.trim().strip_suffix("kB")?.trim().parse::<u64>().ok()
        })
    };
    let total = field("Rss")? * 1024;
    let anonymous = field("Anonymous")? * 1024;
    Some(Resident {
        total,
        anonymous,
        file: total.saturating_sub(anonymous),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn file_with(tag: &str, bytes: &[u8]) -> (std::path::PathBuf, Arc<MappedFile>) {
        let path =
            std::env::temp_dir().join(format!("posegnn-storage-{}-{tag}", std::process::id()));
        std::fs::write(&path, bytes).unwrap();
        let file = MappedFile::open(&path).unwrap();
        (path, file)
    }

    #[test]
    fn mapped_rows_read_the_file_and_copy_when_misaligned_or_changed() {
        let values: Vec<f32> = (0..64).map(|i| i as f32 * 0.5 - 3.0).collect();
        let mut bytes = vec![0u8; 4];
        bytes.extend(values.iter().flat_map(|v| v.to_le_bytes()));
        bytes.push(7);
        let (path, file) = file_with("aligned", &bytes);
        // Aligned: borrowed. Mappings start page-aligned, so byte 4 is aligned for f32.
        let rows = Rows::<f32>::mapped(&file, 4..4 + 256).unwrap();
        assert!(rows.is_mapped());
        assert_eq!(&rows[..], &values[..]);
        let pairs = Rows::<[f32; 2]>::mapped(&file, 4..4 + 256).unwrap();
        assert_eq!(pairs[3], [values[6], values[7]]);
        // Misaligned: the same values, copied.
        let shifted = Rows::<i8>::mapped(&file, 5..9).unwrap();
        assert!(shifted.is_mapped(), "bytes are always aligned");
        let mut moved = bytes.clone();
        moved.insert(0, 0);
        let (path2, file2) = file_with("shifted", &moved[..moved.len() - 1]);
        let copied = Rows::<f32>::mapped(&file2, 5..5 + 256).unwrap();
        assert!(!copied.is_mapped());
        assert_eq!(copied, rows);
        // Ranges past the end or not a whole number of values are refused.
        assert!(Rows::<f32>::mapped(&file, 4..4 + 258).is_none());
        assert!(Rows::<f32>::mapped(&file, 4..bytes.len() + 4).is_none());
        // Changing one copies it out; the file's view is unchanged.
        let mut changed = rows.clone();
        changed.to_mut().push(1.0);
        assert!(!changed.is_mapped() && changed.len() == 65 && rows.len() == 64);
        std::fs::remove_file(path).unwrap();
        std::fs::remove_file(path2).unwrap();
        // Unlinked files stay readable through their mapping.
        assert_eq!(rows[63], values[63]);
    }

    /// Resident KiB of this process's mappings of `path`, from /proc/self/smaps.
    fn mapped_rss_kib(path: &Path) -> Option<u64> {
        let smaps = std::fs::read_to_string("/proc/self/smaps").ok()?;
        let name = path.to_str()?;
        let mut total = 0;
        let mut inside = false;
        for line in smaps.lines() {
            // A mapping's header starts with its address range; its fields with `Name:`.
            if line
                .split_whitespace()
                .next()
                .is_some_and(|t| !t.ends_with(':'))
            {
                inside = line.ends_with(name);
            } else if inside && let Some(rest) = line.strip_prefix("Rss:") {
                total += rest.trim().strip_suffix("kB")?.trim().parse::<u64>().ok()?;
            }
        }
        Some(total)
    }

    #[test]
    fn released_pages_leave_the_resident_set_and_read_back_the_same() {
        let bytes: Vec<u8> = (0..4u32 << 20).map(|i| (i * 7 % 251) as u8).collect();
        let (path, file) = file_with("released", &bytes);
        let sum = |f: &MappedFile| f.bytes().iter().map(|&b| b as u64).sum::<u64>();
        let want = sum(&file);
        let Some(touched) = mapped_rss_kib(&path) else {
            return;
        };
        assert!(
            touched >= 4000,
            "{touched} KiB resident after reading 4 MiB"
        );
        file.release_pages().unwrap();
        let released = mapped_rss_kib(&path).unwrap();
        assert!(released < 100, "{released} KiB still resident");
        assert_eq!(sum(&file), want);
        std::fs::remove_file(path).unwrap();
    }

    #[test]
    fn resident_memory_splits_anonymous_and_file_backed() {
        let Some(r) = resident() else { return };
        assert!(r.total > 0 && r.anonymous <= r.total);
        assert_eq!(r.total, r.anonymous + r.file);
    }
}
