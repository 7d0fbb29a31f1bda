//! Content addressing: a file's BLAKE3 hash, and the hashes of its chunks that let a
//! receiver verify every chunk on its own, as it arrives.
//!
//! A file's identity is its plain BLAKE3 hash (what `b3sum` prints). BLAKE3 is a Merkle
//! tree over 1 KiB chunks, so with chunks of a power-of-two size `c >= 1 KiB` the file
//! splits into subtrees `[k c, (k + 1) c)`; each has a *chaining value* (CV, the BLAKE3
//! paper §2.1), and the CVs merge, as the tree's structure says, into the root: the file's
//! hash. A [`FileDigest`] holds the root and every chunk's CV. The receiver of chunk `k`
//! recomputes its CV (`blake3::hazmat`), so a corrupted chunk is caught before it is
//! written; [`FileDigest::is_consistent`] checks once that the CVs merge to the root, so
//! verified chunks make exactly the file whose hash the job names. A file of one chunk
//! has no interior tree: its single entry is the root hash itself.
//!
//! Hashing reads the file with positioned reads into one chunk buffer per thread (never
//! a memory map), so hashing a 100 GB file costs a few MiB of memory.

use std::fs::File;
use std::io;
use std::path::Path;

use blake3::hazmat::{merge_subtrees_non_root, merge_subtrees_root, ChainingValue, HasherExt, Mode};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// The default chunk size: 4 MiB, a power of two (see the module docs).
pub const CHUNK_SIZE: u32 = 4 << 20;
/// The smallest chunk size: BLAKE3's own chunk, 1 KiB.
pub const MIN_CHUNK_SIZE: u32 = blake3::CHUNK_LEN as u32;

/// A file's length, BLAKE3 hash and per-chunk chaining values.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct FileDigest {
    pub len: u64,
    /// BLAKE3 of the whole file (as `b3sum` prints it).
    pub hash: [u8; 32],
    /// Chunk size in bytes: a power of two, at least [`MIN_CHUNK_SIZE`].
    pub chunk_size: u32,
    /// One entry per chunk (at least one, also for an empty file): the chunk's chaining
    /// value, or for a file of one chunk the file's hash.
    pub chunks: Vec<[u8; 32]>,
}

/// The largest power of two `<= limit`, at least [`MIN_CHUNK_SIZE`] and at most
/// [`CHUNK_SIZE`]: a chunk size whose chunks fit frames of `limit` bytes.
pub fn chunk_size_within(limit: u64) -> u32 {
    let c = if limit == 0 {
        1
    } else {
        1u64 << (63 - limit.leading_zeros())
    };
    c.clamp(MIN_CHUNK_SIZE as u64, CHUNK_SIZE as u64) as u32
}

/// Number of chunks of a file of `len` bytes (at least one).
fn chunk_count(len: u64, chunk_size: u32) -> usize {
    (len.div_ceil(chunk_size as u64) as usize).max(1)
}

impl FileDigest {
    /// Digest bytes already in memory.
    pub fn of_bytes(data: &[u8], chunk_size: u32) -> FileDigest {
        assert!(chunk_size.is_power_of_two() && chunk_size >= MIN_CHUNK_SIZE);
        let n = chunk_count(data.len() as u64, chunk_size);
        let c = chunk_size as usize;
        let chunks: Vec<[u8; 32]> = (0..n)
            .into_par_iter()
            .map(|k| {
                chunk_entry(
                    k,
                    &data[(k * c).min(data.len())..((k + 1) * c).min(data.len())],
                    chunk_size,
                    n,
                )
            })
            .collect();
        FileDigest::from_chunks(data.len() as u64, chunk_size, chunks)
    }

    /// Digest a file, reading it chunk by chunk on all cores (one buffer per thread).
    pub fn of_file(path: &Path, chunk_size: u32) -> io::Result<FileDigest> {
        assert!(chunk_size.is_power_of_two() && chunk_size >= MIN_CHUNK_SIZE);
        let file = crate::formats::open_regular(path)?;
        let len = file.metadata()?.len();
        let n = chunk_count(len, chunk_size);
        let chunks: Vec<[u8; 32]> = (0..n)
            .into_par_iter()
            .map_init(Vec::new, |buf, k| {
                read_chunk(&file, len, chunk_size, k, buf)?;
                Ok(chunk_entry(k, buf, chunk_size, n))
            })
            .collect::<io::Result<_>>()?;
        if file.metadata()?.len() != len {
            return Err(io::Error::other(format!(
                "{} changed size while it was hashed",
                path.display()
            )));
        }
        Ok(FileDigest::from_chunks(len, chunk_size, chunks))
    }

    fn from_chunks(len: u64, chunk_size: u32, chunks: Vec<[u8; 32]>) -> FileDigest {
        let hash = if chunks.len() == 1 {
            chunks[0]
        } else {
            merge(&chunks, true)
        };
        FileDigest {
            len,
            hash,
            chunk_size,
            chunks,
        }
    }

    /// The file's hash as a `blake3::Hash` (constant-time comparison, hex display).
    pub fn hash(&self) -> blake3::Hash {
        blake3::Hash::from(self.hash)
    }

    pub fn chunk_count(&self) -> usize {
        self.chunks.len()
    }

    /// Byte range of chunk `k` in the file.
    pub fn chunk_range(&self, k: usize) -> std::ops::Range<u64> {
        let c = self.chunk_size as u64;
        (k as u64 * c).min(self.len)..((k as u64 + 1) * c).min(self.len)
    }

    /// Whether `data` is chunk `k` of this file.
    pub fn chunk_matches(&self, k: usize, data: &[u8]) -> bool {
        let r = self.chunk_range(k);
        k < self.chunks.len()
            && data.len() as u64 == r.end - r.start
            && blake3::Hash::from(chunk_entry(k, data, self.chunk_size, self.chunks.len()))
                == blake3::Hash::from(self.chunks[k])
    }

    /// Whether the chunk entries fit the length and merge to the hash: then chunks that
    /// pass [`FileDigest::chunk_matches`] make exactly the file of this hash. Check this
    /// once on a digest received from elsewhere.
    pub fn is_consistent(&self) -> bool {
        self.chunk_size.is_power_of_two()
            && self.chunk_size >= MIN_CHUNK_SIZE
            && self.chunks.len() == chunk_count(self.len, self.chunk_size)
            && (self.chunks.len() == 1 || blake3::Hash::from(merge(&self.chunks, true)) == self.hash())
    }
}

/// Read chunk `k` of `file` (of length `len`) into `buf`.
pub fn read_chunk(file: &File, len: u64, chunk_size: u32, k: usize, buf: &mut Vec<u8>) -> io::Result<()> {
    let start = (k as u64 * chunk_size as u64).min(len);
    let end = (start + chunk_size as u64).min(len);
    buf.resize((end - start) as usize, 0);
    read_exact_at(file, buf, start)
}

#[cfg(unix)]
fn read_exact_at(file: &File, buf: &mut [u8], offset: u64) -> io::Result<()> {
    std::os::unix::fs::FileExt::read_exact_at(file, buf, offset)
}

#[cfg(not(unix))]
fn read_exact_at(file: &File, buf: &mut [u8], offset: u64) -> io::Result<()> {
    use std::io::{Read, Seek, SeekFrom};
    let mut f = file.try_clone()?;
    f.seek(SeekFrom::Start(offset))?;
    f.read_exact(buf)
}

/// Chunk `k`'s entry: its chaining value, or for a file of one chunk its root hash.
fn chunk_entry(k: usize, data: &[u8], chunk_size: u32, count: usize) -> [u8; 32] {
    if count == 1 {
        return *blake3::hash(data).as_bytes();
    }
    blake3::Hasher::new()
        .set_input_offset(k as u64 * chunk_size as u64)
        .update(data)
        .finalize_non_root()
}

/// Merge the chaining values of `n >= 1` consecutive chunks as BLAKE3's tree does: the
/// left subtree is the largest power of two of bytes below the total
/// (`hazmat::left_subtree_len`), which in whole chunks of a power-of-two size is the
/// largest power of two `<= n − 1`.
fn merge(cvs: &[ChainingValue], root: bool) -> ChainingValue {
    let n = cvs.len();
    if n == 1 {
        return cvs[0];
    }
    let left = 1usize << (usize::BITS - 1 - (n - 1).leading_zeros());
    let (l, r) = (merge(&cvs[..left], false), merge(&cvs[left..], false));
    if root {
        *merge_subtrees_root(&l, &r, Mode::Hash).as_bytes()
    } else {
        merge_subtrees_non_root(&l, &r, Mode::Hash)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn data(n: usize) -> Vec<u8> {
        (0..n).map(|i| (i * 31 % 251) as u8).collect()
    }

    #[test]
    fn the_root_is_plain_blake3_for_every_length_and_chunk_count() {
        let c = MIN_CHUNK_SIZE as usize;
        for n in [
            0,
            1,
            c - 1,
            c,
            c + 1,
            2 * c,
            3 * c + 5,
            4 * c,
            5 * c,
            7 * c + 1,
            8 * c,
            9 * c,
            13 * c + 3,
        ] {
            let d = data(n);
            let dg = FileDigest::of_bytes(&d, MIN_CHUNK_SIZE);
            assert_eq!(dg.hash(), blake3::hash(&d), "{n} bytes");
            assert!(dg.is_consistent(), "{n} bytes");
            for k in 0..dg.chunk_count() {
                let r = dg.chunk_range(k);
                assert!(dg.chunk_matches(k, &d[r.start as usize..r.end as usize]));
            }
        }
        let d = data(100_000);
        assert_eq!(FileDigest::of_bytes(&d, 4096).hash(), blake3::hash(&d));
    }

    #[test]
    fn a_flipped_bit_or_a_wrong_chunk_is_caught() {
        let d = data(5 * 1024 + 7);
        let dg = FileDigest::of_bytes(&d, 1024);
        let mut bad = d[1024..2048].to_vec();
        bad[100] ^= 1;
        assert!(!dg.chunk_matches(1, &bad));
        assert!(!dg.chunk_matches(2, &d[1024..2048]), "chunk 1's bytes are not chunk 2");
        assert!(!dg.chunk_matches(5, &d[5 * 1024..5 * 1024 + 6]), "short");
        let mut forged = dg.clone();
        forged.chunks[3][0] ^= 1;
        assert!(!forged.is_consistent(), "CVs that do not merge to the hash are refused");
    }

    #[test]
    fn files_hash_like_bytes() {
        let dir = tempfile::tempdir().unwrap();
        let d = data(50_000);
        let p = dir.path().join("f");
        std::fs::write(&p, &d).unwrap();
        assert_eq!(FileDigest::of_file(&p, 2048).unwrap(), FileDigest::of_bytes(&d, 2048));
        assert_eq!(chunk_size_within(1 << 30), CHUNK_SIZE);
        assert_eq!(chunk_size_within(70_000), 65_536);
        assert_eq!(chunk_size_within(10), MIN_CHUNK_SIZE);
    }
}
