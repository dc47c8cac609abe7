//! `--shard K/N`: a deterministic share of the reference views.

use std::fmt;
use std::str::FromStr;

use crate::error::{Error, Result};

/// Shard `index` of `count` (`0 <= index < count`): the reference views at positions
/// `index, index + count, index + 2 * count, ..` of the run's view list. The N shards cover every
/// view exactly once, whichever machine runs them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl Shard {
    /// The whole run.
    pub const ALL: Shard = Shard { index: 0, count: 1 };

    pub fn new(index: usize, count: usize) -> Result<Self> {
        if count == 0 {
            return Err(bad(&format!("{index}/{count}"), "N must be at least 1"));
        }
        if index >= count {
            return Err(bad(
                &format!("{index}/{count}"),
                &format!(
                    "K must be below N: shards are numbered 0 to {} (a Slurm array: --array=0-{})",
                    count - 1,
                    count - 1
                ),
            ));
        }
        Ok(Self { index, count })
    }

    /// This shard's part of `views`, in order.
    pub fn select<T: Copy>(&self, views: &[T]) -> Vec<T> {
        views.iter().enumerate().filter(|(i, _)| i % self.count == self.index).map(|(_, v)| *v).collect()
    }
}

fn bad(value: &str, msg: &str) -> Error {
    Error::InvalidOption { name: "--shard", value: value.to_string(), msg: msg.to_string() }
}

impl FromStr for Shard {
    type Err = Error;

    /// `K/N`, e.g. `0/4`.
    fn from_str(s: &str) -> Result<Self> {
        let (k, n) =
            s.split_once('/').ok_or_else(|| bad(s, "expected K/N, e.g. 0/4 (shard K of N, K from 0)"))?;
        let parse = |t: &str| {
            t.trim().parse::<usize>().map_err(|_| bad(s, "K and N must be whole numbers, e.g. 0/4"))
        };
        Shard::new(parse(k)?, parse(n)?)
    }
}

impl fmt::Display for Shard {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_partition_the_views() {
        let views: Vec<usize> = (0..11).collect();
        let mut all: Vec<usize> = (0..3).flat_map(|k| Shard::new(k, 3).unwrap().select(&views)).collect();
        all.sort();
        assert_eq!(all, views);
        assert_eq!("1/3".parse::<Shard>().unwrap().select(&views), vec![1, 4, 7, 10]);
        assert_eq!(Shard::ALL.select(&views), views);
        for bad in ["3/2", "2/2", "0/0", "x/2", "1", "-1/2"] {
            let e = bad.parse::<Shard>().unwrap_err().to_string();
            assert!(e.contains("--shard") && e.contains(bad), "{bad}: {e}");
        }
        assert!("3/2".parse::<Shard>().unwrap_err().to_string().contains("0 to 1"));
    }
}
