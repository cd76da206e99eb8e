//! The three disjoint ranges of world seeds, so that robots are judged on worlds no dataset came
//! from and no decision is taken on the worlds a result is reported on:
//!
//! | split | seeds | used for |
//! |---|---|---|
//! | training | `0 .. 1_000_000` | data collection only (every shipped dataset) |
//! | dev | `1_000_000 .. 2_000_000` | every tuning decision (planner settings, recipes) |
//! | test | `2_000_000 .. 3_000_000` | reported results, never a decision |
//!
//! A world is `(environment family, seed)`; the same seed in two families gives two unrelated
//! worlds. Seeds at and above 3,000,000 belong to no split: they are for worlds nobody here
//! has looked at (others' checks).

use std::fmt;
use std::ops::Range;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// Which range a world seed is drawn from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum WorldSplit {
    /// Worlds that datasets are collected in.
    Train,
    /// Worlds that settings are tuned on.
    Dev,
    /// Worlds that results are reported on.
    Test,
}

impl WorldSplit {
    /// All splits, in order.
    pub const ALL: [WorldSplit; 3] = [Self::Train, Self::Dev, Self::Test];

    /// The split's seeds.
    pub fn range(self) -> Range<u64> {
        match self {
            Self::Train => 0..1_000_000,
            Self::Dev => 1_000_000..2_000_000,
            Self::Test => 2_000_000..3_000_000,
        }
    }

    /// The `i`-th world seed of the split.
    ///
    /// # Panics
    /// When `i` is past the split's end (a million worlds).
    pub fn seed(self, i: u64) -> u64 {
        let r = self.range();
        assert!(i < r.end - r.start, "world {i} is past the end of the {self} split");
        r.start + i
    }

    /// Checks that the split holds the worlds `first .. first + count` (indices into it, as
    /// [`WorldSplit::seed`] takes them).
    ///
    /// # Errors
    /// A message saying that the indices are not seeds, with the split's seed range.
    pub fn check_indices(self, first: u64, count: u64) -> Result<(), String> {
        let r = self.range();
        let n = r.end - r.start;
        if first.checked_add(count).is_none_or(|end| end > n) {
            return Err(format!(
                "worlds {first} .. {first} + {count} run past the {self} split, which holds {n} \
                 worlds: world numbers are indices into it (seeds {} + index), not seeds",
                r.start
            ));
        }
        Ok(())
    }

    /// Checks that the worlds `seed .. seed + worlds` are all training worlds (the only ones data
    /// may come from).
    ///
    /// # Errors
    /// A message naming the seeds and every split's range.
    pub fn check_training(seed: u64, worlds: u64) -> Result<(), String> {
        if worlds == 0 {
            return Err("--worlds must be at least 1".into());
        }
        let train = Self::Train.range();
        let last = seed.saturating_add(worlds - 1);
        if train.contains(&seed) && train.contains(&last) {
            return Ok(());
        }
        Err(format!(
            "--seed {seed} --worlds {worlds} reaches world {last}, outside the training worlds \
             {}..{}: dev worlds ({:?}) and test worlds ({:?}) are for tuning and reporting, \
             never for data",
            train.start,
            train.end,
            Self::Dev.range(),
            Self::Test.range()
        ))
    }

    /// The split a seed belongs to, if any.
    pub fn of(seed: u64) -> Option<Self> {
        Self::ALL.into_iter().find(|s| s.range().contains(&seed))
    }

    /// Name on the command line and in reports.
    pub fn name(self) -> &'static str {
        match self {
            Self::Train => "train",
            Self::Dev => "dev",
            Self::Test => "test",
        }
    }
}

impl fmt::Display for WorldSplit {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for WorldSplit {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "train" => Ok(Self::Train),
            "dev" => Ok(Self::Dev),
            "test" => Ok(Self::Test),
            _ => Err(format!("unknown world split '{s}'; valid: train, dev, test")),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splits_are_disjoint_and_seeds_land_in_their_split() {
        for a in WorldSplit::ALL {
            for b in WorldSplit::ALL {
                if a != b {
                    let (ra, rb) = (a.range(), b.range());
                    assert!(ra.end <= rb.start || rb.end <= ra.start, "{a} overlaps {b}");
                }
            }
            assert_eq!(WorldSplit::of(a.seed(0)), Some(a));
            assert_eq!(WorldSplit::of(a.seed(999_999)), Some(a));
            assert_eq!(a.name().parse::<WorldSplit>().unwrap(), a);
        }
        assert_eq!(WorldSplit::of(3_000_000), None);
        assert!(WorldSplit::Dev.check_indices(999_990, 10).is_ok());
        let e = WorldSplit::Dev.check_indices(1_000_005, 10).unwrap_err();
        assert!(e.contains("not seeds") && e.contains("1000000"), "{e}");
        assert!(WorldSplit::Test.check_indices(u64::MAX, 2).is_err());
        assert!(WorldSplit::check_training(999_999, 1).is_ok());
        assert!(WorldSplit::check_training(999_999, 2).unwrap_err().contains("1000000"));
    }
}
