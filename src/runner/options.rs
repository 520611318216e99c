//! What a caller asks of `run` ([`RunOptions`], with the [`Selection`] of cells it computes)
//! and what a finished run leaves behind ([`RunOutcome`]).

use std::path::PathBuf;

/// How `run` behaves.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Recompute cells whose record is already there.
    pub force: bool,
    /// Print the cells and which are cached; compute nothing.
    pub dry_run: bool,
    /// Results root instead of the spec's `output.dir`.
    pub out: Option<PathBuf>,
    /// Which cells to compute (the others are left to other processes).
    pub select: Selection,
    /// Device instead of the spec's `device:` (`cpu` or `cuda:N`; `--device`).
    pub device: Option<String>,
    /// Cells computed at once (`--jobs`; 0 and 1: one after the other).
    pub jobs: usize,
    /// Print the per-trial loading notes (`-v`), not only their summary.
    pub verbose: bool,
}

/// Which cells of a study one `run` computes. A partial run writes its cells' records and
/// the manifest but no tables: `report` renders them once every cell has finished.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Selection {
    /// Every cell.
    #[default]
    All,
    /// One cell by its 0-based index (`--cell I`, a Slurm array task).
    Cell(usize),
    /// Every cell whose index is `index` modulo `count` (`--shard k/n`).
    Shard {
        /// k, 0-based.
        index: usize,
        /// n.
        count: usize,
    },
}

impl Selection {
    /// Parses `k/n` (`0 <= k < n`).
    pub fn parse_shard(text: &str) -> anyhow::Result<Self> {
        let bad = || anyhow::anyhow!("--shard: expected k/n with 0 <= k < n (e.g. 0/4), got {text:?}");
        let (k, n) = text.split_once('/').ok_or_else(bad)?;
        let (index, count): (usize, usize) =
            (k.trim().parse().map_err(|_| bad())?, n.trim().parse().map_err(|_| bad())?);
        anyhow::ensure!(index < count, bad());
        Ok(Selection::Shard { index, count })
    }

    /// Whether cell `i` is computed.
    pub fn includes(self, i: usize) -> bool {
        match self {
            Selection::All => true,
            Selection::Cell(c) => c == i,
            Selection::Shard { index, count } => i % count == index,
        }
    }

    /// Fails when a `--cell` index is not one of the spec's `cells` cells.
    pub(super) fn check(self, cells: usize) -> anyhow::Result<()> {
        if let Selection::Cell(c) = self {
            anyhow::ensure!(
                c < cells,
                "--cell {c}: the spec has {cells} cells (indices 0..={})",
                cells.saturating_sub(1)
            );
        }
        Ok(())
    }
}

/// What a finished run leaves behind.
#[derive(Debug, Clone)]
pub struct RunOutcome {
    /// The results folder.
    pub dir: PathBuf,
    /// The tables as printed on the terminal.
    pub tables: String,
}
