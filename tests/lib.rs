//! Integration tests across the flexrec crates; the tests live in `tests/`.
