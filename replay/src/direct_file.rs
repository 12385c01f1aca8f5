//! A file written around the page cache (`O_DIRECT`): the `.rrd` writer's output.
//!
//! Written through the page cache, each 4 KiB page of a large file costs the kernel an
//! allocation, a copy and its dirty-page accounting, and later the writeback: measured on a
//! 2-core VM (ext4), `dd` of 800 MiB took 1.56 s of system CPU buffered and 0.12 s with
//! `oflag=direct`, and the `.rrd` writer thread spent 1.35 s of a replay's 8.4 s in that copy.
//! With `O_DIRECT` the device reads the blocks from this process's buffer. Blocks go out whole
//! and aligned from one aligned buffer; the last, partial block is written padded and the file
//! cut to its length. Where the filesystem refuses `O_DIRECT` (tmpfs) the file is written
//! through the page cache as before.

use std::fs::File;
use std::io::{self, Write};
use std::os::unix::fs::{FileExt as _, OpenOptionsExt as _};
use std::path::Path;

/// Alignment of the buffer, file offsets and lengths `O_DIRECT` needs (the largest logical
/// block size in use).
const ALIGN: usize = 4096;
/// Bytes handed to the device per write.
const BLOCK_BYTES: usize = 4 << 20;

/// The output file.
pub(crate) enum OutFile {
    /// Written around the page cache.
    Direct(DirectFile),
    /// Through the page cache (the filesystem refused `O_DIRECT`).
    Buffered(io::BufWriter<File>),
}

impl OutFile {
    /// Creates `path` (truncating it), around the page cache where the filesystem allows it.
    pub(crate) fn create(path: &Path) -> io::Result<Self> {
        let direct = std::fs::OpenOptions::new()
            .write(true)
            .create(true)
            .truncate(true)
            .custom_flags(rustix::fs::OFlags::DIRECT.bits() as i32)
            .open(path);
        match direct {
            Ok(file) => Ok(Self::Direct(DirectFile::new(file))),
            Err(e) => {
                tracing::debug!(
                    "{}: no O_DIRECT ({e}), writing through the page cache",
                    path.display()
                );
                Ok(Self::Buffered(io::BufWriter::with_capacity(
                    1 << 20,
                    File::create(path)?,
                )))
            }
        }
    }

    /// Writes what is buffered and cuts the file to the bytes written.
    pub(crate) fn finish(&mut self) -> io::Result<()> {
        match self {
            Self::Direct(d) => d.finish(),
            Self::Buffered(b) => b.flush(),
        }
    }
}

impl Write for OutFile {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        match self {
            Self::Direct(d) => d.write(buf),
            Self::Buffered(b) => b.write(buf),
        }
    }

    fn write_all(&mut self, buf: &[u8]) -> io::Result<()> {
        match self {
            Self::Direct(d) => d.write_all(buf),
            Self::Buffered(b) => b.write_all(buf),
        }
    }

    fn flush(&mut self) -> io::Result<()> {
        match self {
            Self::Direct(d) => d.flush(),
            Self::Buffered(b) => b.flush(),
        }
    }
}

/// A file opened with `O_DIRECT`, written in aligned blocks from an aligned buffer.
pub(crate) struct DirectFile {
    file: File,
    /// Backing store of the buffer; the buffer is `storage[start..start + BLOCK_BYTES]`.
    storage: Vec<u8>,
    start: usize,
    /// Bytes in the buffer.
    filled: usize,
    /// File offset of the buffer's first byte (a multiple of `ALIGN`).
    offset: u64,
}

impl DirectFile {
    fn new(file: File) -> Self {
        let storage = vec![0u8; BLOCK_BYTES + ALIGN];
        let start = (ALIGN - storage.as_ptr() as usize % ALIGN) % ALIGN;
        Self {
            file,
            storage,
            start,
            filled: 0,
            offset: 0,
        }
    }

    /// Writes the first `len` bytes of the buffer at the buffer's offset (`len` a multiple of
    /// `ALIGN`).
    fn write_block(&mut self, len: usize) -> io::Result<()> {
        let block = &self.storage[self.start..self.start + len];
        self.file.write_all_at(block, self.offset)
    }

    /// Writes the buffered bytes padded to a whole block (the buffer keeps them: the next
    /// full block rewrites that block) and cuts the file to its length.
    fn write_partial(&mut self) -> io::Result<()> {
        if self.filled == 0 {
            return Ok(());
        }
        let padded = self.filled.div_ceil(ALIGN) * ALIGN;
        self.storage[self.start + self.filled..self.start + padded].fill(0);
        self.write_block(padded)?;
        self.file.set_len(self.offset + self.filled as u64)
    }

    fn finish(&mut self) -> io::Result<()> {
        self.write_partial()?;
        self.file.sync_data()
    }
}

impl Write for DirectFile {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let room = BLOCK_BYTES - self.filled;
        let n = room.min(buf.len());
        let at = self.start + self.filled;
        self.storage[at..at + n].copy_from_slice(&buf[..n]);
        self.filled += n;
        if self.filled == BLOCK_BYTES {
            self.write_block(BLOCK_BYTES)?;
            self.offset += BLOCK_BYTES as u64;
            // (A partial block a flush wrote padded lay here: it is overwritten whole.)
            self.filled = 0;
        }
        Ok(n)
    }

    /// Writes the buffered bytes (the last block padded, the file cut to its length).
    fn flush(&mut self) -> io::Result<()> {
        self.write_partial()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_every_byte_across_blocks_flushes_and_an_unaligned_end() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("out.bin");
        let mut out = OutFile::create(&path).unwrap();
        let mut expected = Vec::new();
        let mut x = 1u32;
        // Pieces of every size across several blocks, a flush in the middle of a block.
        for i in 0..400usize {
            let piece: Vec<u8> = (0..(i * 7919 + 13) % 70_001)
                .map(|_| {
                    x = x.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                    (x >> 24) as u8
                })
                .collect();
            out.write_all(&piece).unwrap();
            expected.extend_from_slice(&piece);
            if i == 123 {
                out.flush().unwrap();
                assert_eq!(std::fs::read(&path).unwrap(), expected);
            }
        }
        assert!(expected.len() > 3 * BLOCK_BYTES && expected.len() % ALIGN != 0);
        out.finish().unwrap();
        drop(out);
        assert_eq!(std::fs::read(&path).unwrap(), expected);
    }
}
