//! A `std::io::Write` over a loaned, not yet initialised shared-memory slice.

use std::io;
use std::mem::MaybeUninit;

/// Writes bytes straight into a loaned shared-memory sample, so serde/CDR encoders serialise in place without
/// an intermediate `Vec`. Append-only; writing past the end of the loan fails with
/// [`io::ErrorKind::WriteZero`].
#[derive(Debug)]
pub struct SliceWriter<'a> {
    buf: &'a mut [MaybeUninit<u8>],
    pos: usize,
}

impl<'a> SliceWriter<'a> {
    pub(crate) fn new(buf: &'a mut [MaybeUninit<u8>]) -> Self {
        Self { buf, pos: 0 }
    }

    /// Bytes written so far.
    pub fn position(&self) -> usize {
        self.pos
    }

    /// Bytes that still fit.
    pub fn remaining(&self) -> usize {
        self.buf.len() - self.pos
    }

    /// Zeroes the unwritten tail so the whole loan is initialised, and returns the bytes written.
    pub(crate) fn finish(self) -> usize {
        for byte in &mut self.buf[self.pos..] {
            byte.write(0);
        }
        self.pos
    }
}

impl io::Write for SliceWriter<'_> {
    fn write(&mut self, data: &[u8]) -> io::Result<usize> {
        if data.is_empty() {
            return Ok(0);
        }
        let n = data.len().min(self.remaining());
        if n == 0 {
            return Err(io::Error::new(
                io::ErrorKind::WriteZero,
                format!(
                    "loaned sample of {} bytes is full, {} more bytes do not fit",
                    self.buf.len(),
                    data.len()
                ),
            ));
        }
        self.buf[self.pos..self.pos + n].write_copy_of_slice(&data[..n]);
        self.pos += n;
        Ok(n)
    }

    fn flush(&mut self) -> io::Result<()> {
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    #[test]
    fn writes_append_and_overflow_is_an_error() {
        let mut mem = [MaybeUninit::<u8>::uninit(); 8];
        let mut w = SliceWriter::new(&mut mem);
        w.write_all(b"abc").unwrap();
        assert_eq!((w.position(), w.remaining()), (3, 5));
        let e = w.write_all(b"defghij").unwrap_err();
        assert_eq!(e.kind(), io::ErrorKind::WriteZero);
        assert!(e.to_string().contains("8 bytes"), "{e}");
        let mut mem = [MaybeUninit::<u8>::uninit(); 6];
        let mut w = SliceWriter::new(&mut mem);
        w.write_all(b"xy").unwrap();
        assert_eq!(w.finish(), 2);
    }
}
