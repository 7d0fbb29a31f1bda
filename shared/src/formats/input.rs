//! A particle file's bytes, memory-mapped, and the window-by-window view the parsers
//! stream over.

use super::*;

/// A particle file's bytes: memory-mapped, so that a 10 GB file costs no heap and the
/// kernel pages it in as the parsers stream over it.
pub(crate) struct Input {
    map: Option<memmap2::Mmap>,
}

/// Open a particle file for reading, refusing what is not an ordinary file before
/// opening it: a folder, and a FIFO, device or socket, which would block the open (a
/// FIFO waits for a writer) or give other bytes on each of the several reads a render
/// makes (the scan, the hash, each worker's load).
pub(crate) fn open_regular(path: &Path) -> std::io::Result<std::fs::File> {
    let meta = std::fs::metadata(path)?;
    if meta.is_dir() {
        return Err(std::io::Error::other("it is a folder, not a file"));
    }
    if !meta.is_file() {
        return Err(std::io::Error::other(
            "it is not an ordinary file (a FIFO, device or socket), and a render reads its particle files more than once; write the particles to a file",
        ));
    }
    std::fs::File::open(path)
}

impl Input {
    pub(crate) fn open(path: &Path) -> Result<Input, FormatError> {
        let io = |source| FormatError::Io {
            path: path.to_owned(),
            source,
        };
        let file = open_regular(path).map_err(io)?;
        let len = file.metadata().map_err(io)?.len();
        if len == 0 {
            return Ok(Input { map: None });
        }
        // SAFETY: the map is read-only and private to this load. Another process
        // truncating the file while we read it would fault (SIGBUS); that is the usual
        // contract of memory-mapped input and the price of not copying gigabytes.
        let map = unsafe { memmap2::Mmap::map(&file) }.map_err(io)?;
        #[cfg(unix)]
        let _ = map.advise(memmap2::Advice::Sequential);
        Ok(Input { map: Some(map) })
    }

    pub(crate) fn source(&self) -> Source<'_> {
        self.source_probing(None)
    }

    /// The bytes, for a read that records the attribute columns' range in `probe`.
    pub(crate) fn source_probing<'a>(&'a self, probe: Option<&'a RangeProbe>) -> Source<'a> {
        Source {
            data: self.map.as_deref().unwrap_or(&[]),
            map: self.map.as_ref(),
            probe,
        }
    }
}

/// The bytes a parser reads, and a way to hand back the pages it has finished with.
///
/// Resident pages of a memory map count towards the process's memory until unmapped;
/// parsers work through the file in windows and release each window once its particles
/// are in the output, so peak memory stays near the output's size plus one window.
pub(crate) struct Source<'a> {
    data: &'a [u8],
    map: Option<&'a memmap2::Mmap>,
    /// Set when this read gathers the range of `color_by` / `opacity_by`.
    pub(crate) probe: Option<&'a RangeProbe>,
}

impl<'a> Source<'a> {
    /// Bytes already in memory (tests): nothing to release.
    #[cfg(test)]
    pub(crate) fn in_memory(data: &'a [u8]) -> Source<'a> {
        Source {
            data,
            map: None,
            probe: None,
        }
    }

    pub(crate) fn bytes(&self) -> &'a [u8] {
        self.data
    }

    /// The parser is done with `done`, a sub-slice of [`Source::bytes`]: drop its pages
    /// from this process (they stay in the page cache and fault back in if read again).
    pub(crate) fn release(&self, done: &[u8]) {
        let Some(map) = self.map else { return };
        let offset = (done.as_ptr() as usize).wrapping_sub(self.data.as_ptr() as usize);
        if done.is_empty() || offset >= self.data.len() || done.len() > self.data.len() - offset {
            return;
        }
        #[cfg(unix)]
        {
            // SAFETY: the map is a read-only view of a file. MADV_DONTNEED only drops the
            // pages from our page tables; a later read faults them in again from the
            // file with the same bytes, so no live slice into the map changes. Failure
            // (an unaligned kernel, say) costs memory, not correctness, so it is ignored.
            let _ = unsafe { map.unchecked_advise_range(memmap2::UncheckedAdvice::DontNeed, offset, done.len()) };
        }
        #[cfg(not(unix))]
        let _ = map;
    }
}

/// Bytes per window of the windowed parsers.
#[cfg(not(test))]
pub(crate) const WINDOW: usize = 64 << 20;
/// Small under test, so that the unit tests cross window boundaries.
#[cfg(test)]
pub(crate) const WINDOW: usize = 64 << 10;
