//! A small file of `N` little-endian u64 counters that outlives the process: the actor's
//! transitions ledger (`alsac_actor::ledger`) and the actor host bridge's ledger
//! (`alsac_bridge::ledger`) are two layouts of it. It is opened (or created, with its folder)
//! for read and write, read with the words a short file lacks as 0, and written a run of
//! adjacent words at a time in one `pwrite`, so that a process killed while it moves a count
//! from one word to another completes the write or never starts it. What the words mean, and
//! how a start treats what the previous process left, is the ledger's.

use std::fs::{File, OpenOptions};
use std::io;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

/// The most words a counter file holds (writes use a stack buffer of this size: they are on
/// the actors' publish path, which does not allocate).
pub const MAX_WORDS: usize = 8;

/// An open counter file of `N` words (at most [`MAX_WORDS`]).
#[derive(Debug)]
pub struct CounterFile<const N: usize> {
    file: File,
    path: PathBuf,
}

impl<const N: usize> CounterFile<N> {
    /// Opens or creates the file at `path` (and its folder) and reads its words.
    pub fn open(path: &Path) -> io::Result<(Self, [u64; N])> {
        const {
            assert!(
                N <= MAX_WORDS,
                "a counter file holds at most MAX_WORDS words"
            )
        };
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir)?;
        }
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(path)?;
        let words = read_words(&file)?;
        Ok((
            Self {
                file,
                path: path.to_path_buf(),
            },
            words,
        ))
    }

    /// The file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Writes `words` over the words from index `from` on, in one `pwrite`.
    ///
    /// # Panics
    /// If the words do not fit in the file's `N` (a caller's bug, never input).
    pub fn write(&self, from: usize, words: &[u64]) -> io::Result<()> {
        assert!(
            from + words.len() <= N,
            "counter file: words {from}.. past {N}"
        );
        let mut bytes = [0u8; 8 * MAX_WORDS];
        for (chunk, w) in bytes.chunks_exact_mut(8).zip(words) {
            chunk.copy_from_slice(&w.to_le_bytes());
        }
        self.file
            .write_all_at(&bytes[..8 * words.len()], 8 * from as u64)
    }
}

/// Reads the words of the file at `path` without opening it for writing.
pub fn read<const N: usize>(path: &Path) -> io::Result<[u64; N]> {
    read_words(&File::open(path)?)
}

fn read_words<const N: usize>(file: &File) -> io::Result<[u64; N]> {
    let mut bytes = [0u8; 8 * MAX_WORDS];
    let len = (file.metadata()?.len() as usize).min(8 * N);
    if len > 0 {
        file.read_exact_at(&mut bytes[..len], 0)?;
    }
    let mut words = [0u64; N];
    for (w, chunk) in words.iter_mut().zip(bytes.chunks_exact(8)) {
        let mut b = [0u8; 8];
        b.copy_from_slice(chunk);
        *w = u64::from_le_bytes(b);
    }
    Ok(words)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn words_round_trip_and_a_short_file_reads_as_zeros_where_it_ends() {
        let dir = std::env::temp_dir().join(format!("alsac-counter-file-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let path = dir.join("sub").join("c.bin");
        assert!(read::<3>(&path).is_err(), "a missing file is an error");
        let (f, words) = CounterFile::<3>::open(&path).expect("open creates the folder");
        assert_eq!(words, [0, 0, 0]);
        f.write(1, &[7, 9]).expect("write");
        assert_eq!(read::<3>(&path).expect("read"), [0, 7, 9]);
        f.write(0, &[5]).expect("write");
        drop(f);
        let (_, words) = CounterFile::<3>::open(&path).expect("reopen");
        assert_eq!(words, [5, 7, 9]);
        // A file of one word (an older, shorter layout, or a cut write) reads as that word
        // and zeros.
        std::fs::write(&path, 11u64.to_le_bytes()).expect("write");
        assert_eq!(read::<3>(&path).expect("read"), [11, 0, 0]);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    #[should_panic(expected = "past 2")]
    fn a_write_past_the_end_is_a_bug() {
        let dir = std::env::temp_dir().join(format!("alsac-counter-file-p-{}", std::process::id()));
        let (f, _) = CounterFile::<2>::open(&dir.join("c.bin")).expect("open");
        let _ = f.write(1, &[1, 2]);
    }
}
