//! A file written around the page cache (`O_DIRECT`): the `.rrd` writer's output.
//!
//! Written through the page cache, each 4 KiB page of a large file costs the kernel an
//! allocation, a copy and its dirty-page accounting, and later the writeback: measured on a
//! 2-core VM (ext4), `dd` of 800 MiB took 1.56 s of system CPU buffered and 0.12 s with
//! `oflag=direct`, and the `.rrd` writer thread spent 1.35 s of a replay's 8.4 s in that copy.
//! With `O_DIRECT` the device reads the blocks from this process's buffer. Blocks go out whole
//! and aligned from aligned buffers, written by a thread of their own while the next fills; the
//! last, partial block is written padded and the file cut to its length. Where the filesystem refuses `O_DIRECT` (tmpfs) the file is written
//! through the page cache as before.

use std::fs::File;
use std::io::{self, Write};
use std::os::unix::fs::{FileExt as _, OpenOptionsExt as _};
use std::path::Path;

/// Alignment of the buffer, file offsets and lengths `O_DIRECT` needs (the largest logical
/// block size in use).
const ALIGN: usize = 4096;
/// Bytes handed to the device per write. 16 MiB writes were tried: `dd oflag=direct` is faster
/// in them, but the replay was not, and three of them hold 32 MiB more.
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
            Ok(file) => Ok(Self::Direct(DirectFile::new(file)?)),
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

/// Blocks of the file in memory at once (16 MiB: one filling, up to three queued for or being
/// written by the `rrd-io` thread): the writer
/// fills the next block while the device takes the last, instead of waiting for each write
/// (about 6 ms per block here), which held up the encoders and, behind them, the whole replay.
const BLOCKS_IN_FLIGHT: usize = 4;

/// A block-sized buffer aligned for `O_DIRECT`.
struct AlignedBlock {
    /// Backing store; the block is `storage[start..start + BLOCK_BYTES]`.
    storage: Vec<u8>,
    start: usize,
}

impl AlignedBlock {
    fn new() -> Self {
        let storage = vec![0u8; BLOCK_BYTES + ALIGN];
        let start = (ALIGN - storage.as_ptr() as usize % ALIGN) % ALIGN;
        Self { storage, start }
    }

    fn bytes(&self, len: usize) -> &[u8] {
        &self.storage[self.start..self.start + len]
    }

    fn bytes_mut(&mut self) -> &mut [u8] {
        &mut self.storage[self.start..self.start + BLOCK_BYTES]
    }
}

/// A file opened with `O_DIRECT`, written in aligned blocks: whole blocks by the `rrd-io`
/// thread, the last, partial one (at a flush or the end) by the caller once the thread has
/// written everything before it.
pub(crate) struct DirectFile {
    file: std::sync::Arc<File>,
    /// The block being filled.
    block: AlignedBlock,
    /// Bytes in it.
    filled: usize,
    /// File offset of its first byte (a multiple of `ALIGN`).
    offset: u64,
    /// Blocks free to fill next.
    spare: Vec<AlignedBlock>,
    /// Whole blocks to the I/O thread (`None` once it is told to end).
    to_io: Option<std::sync::mpsc::SyncSender<(AlignedBlock, u64)>>,
    /// Blocks back from it, with how their write went.
    written: std::sync::mpsc::Receiver<(AlignedBlock, io::Result<()>)>,
    /// Blocks sent and not yet back.
    in_flight: usize,
    io: Option<std::thread::JoinHandle<()>>,
}

impl DirectFile {
    fn new(file: File) -> io::Result<Self> {
        let file = std::sync::Arc::new(file);
        let (to_io, blocks) =
            std::sync::mpsc::sync_channel::<(AlignedBlock, u64)>(BLOCKS_IN_FLIGHT);
        let (back, written) = std::sync::mpsc::channel();
        let device = file.clone();
        let io = std::thread::Builder::new()
            .name("rrd-io".into())
            .spawn(move || {
                for (block, offset) in blocks {
                    let result = device.write_all_at(block.bytes(BLOCK_BYTES), offset);
                    if back.send((block, result)).is_err() {
                        break;
                    }
                }
                crate::thread_cpu::record_current();
            })?;
        Ok(Self {
            file,
            block: AlignedBlock::new(),
            filled: 0,
            offset: 0,
            spare: Vec::new(),
            to_io: Some(to_io),
            written,
            in_flight: 0,
            io: Some(io),
        })
    }

    /// Takes back one written block; the first failed write is the error.
    fn take_back(&mut self) -> io::Result<()> {
        let (block, result) = self
            .written
            .recv()
            .map_err(|_| io::Error::other("the rrd-io thread ended"))?;
        self.in_flight -= 1;
        self.spare.push(block);
        result
    }

    /// Hands the full block to the I/O thread and starts the next.
    fn send_block(&mut self) -> io::Result<()> {
        let next = match self.spare.pop() {
            Some(b) => b,
            None if self.in_flight + 1 < BLOCKS_IN_FLIGHT => AlignedBlock::new(),
            None => {
                self.take_back()?;
                self.spare.pop().unwrap_or_else(AlignedBlock::new)
            }
        };
        let full = std::mem::replace(&mut self.block, next);
        let to_io = self
            .to_io
            .as_ref()
            .ok_or_else(|| io::Error::other("the rrd-io thread ended"))?;
        to_io
            .send((full, self.offset))
            .map_err(|_| io::Error::other("the rrd-io thread ended"))?;
        self.in_flight += 1;
        self.offset += BLOCK_BYTES as u64;
        self.filled = 0;
        Ok(())
    }

    /// Waits until every whole block sent is written; the first failed write is the error.
    fn drain(&mut self) -> io::Result<()> {
        let mut first_error = None;
        while self.in_flight > 0 {
            if let Err(e) = self.take_back() {
                first_error.get_or_insert(e);
            }
        }
        first_error.map_or(Ok(()), Err)
    }

    /// Writes the buffered bytes padded to a whole block (the buffer keeps them: the next
    /// full block rewrites that block) and cuts the file to its length, after every block
    /// before them.
    fn write_partial(&mut self) -> io::Result<()> {
        self.drain()?;
        if self.filled == 0 {
            return Ok(());
        }
        let padded = self.filled.div_ceil(ALIGN) * ALIGN;
        self.block.bytes_mut()[self.filled..padded].fill(0);
        self.file
            .write_all_at(self.block.bytes(padded), self.offset)?;
        self.file.set_len(self.offset + self.filled as u64)
    }

    /// Writes what is left. The file is not synced to stable storage (neither is the page-cache
    /// path, nor the rerun SDK's file sink): once the writes return, every byte is the kernel's,
    /// and a later reader sees them. A `sync_data` here waited 0.64 s for the device's cache
    /// flush at the end of a 2.3 s replay.
    fn finish(&mut self) -> io::Result<()> {
        self.write_partial()
    }
}

impl Drop for DirectFile {
    fn drop(&mut self) {
        // Ends the I/O thread once it has written what it holds.
        self.to_io = None;
        if let Some(io) = self.io.take() {
            let _ = io.join();
        }
    }
}

impl Write for DirectFile {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let room = BLOCK_BYTES - self.filled;
        let n = room.min(buf.len());
        let at = self.filled;
        self.block.bytes_mut()[at..at + n].copy_from_slice(&buf[..n]);
        self.filled += n;
        if self.filled == BLOCK_BYTES {
            // (A partial block a flush wrote padded lay here: it is overwritten whole.)
            self.send_block()?;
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
        for i in 0..1800usize {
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
