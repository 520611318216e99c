//! Splits: which trials train and which are scored as seen or novel, checked against the
//! data (a rule that selects nothing, or names an object that does not exist, is an error
//! naming its key path).

use super::Dataset;
use crate::spec::{SplitsSpec, TrialSelector};
use serde::{Deserialize, Serialize};
use std::collections::BTreeSet;

/// Which part of a study a trial was scored in.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq, PartialOrd, Ord, Hash)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    /// A training trial (scored for the per-object table only).
    Train,
    /// A test trial of an object also in train.
    TestSeen,
    /// A test trial of an object not in train.
    TestNovel,
}

impl Role {
    /// Whether the role is one of the test roles.
    pub fn is_test(self) -> bool {
        self != Role::Train
    }
}

/// One train/test division of the trials.
#[derive(Debug, Clone, PartialEq)]
pub struct Fold {
    /// The held-out object of a leave-one-object-out fold; `None` for the named splits.
    pub holdout: Option<u32>,
    /// Indices (into `Dataset::trials`) of the training trials.
    pub train: Vec<usize>,
    /// Indices of the scored test trials with their role.
    pub test: Vec<(usize, Role)>,
}

impl Fold {
    /// Every trial of the fold with its role: train trials first, then test trials.
    pub fn scored(&self) -> Vec<(usize, Role)> {
        self.train.iter().map(|&i| (i, Role::Train)).chain(self.test.iter().copied()).collect()
    }
}

fn matches(sel: &TrialSelector, ds: &Dataset, i: usize) -> bool {
    let t = &ds.trials[i];
    sel.folder.as_ref().is_none_or(|f| *f == t.folder)
        && sel.seen.is_none_or(|s| s == t.meta.seen)
        && sel.objects.as_ref().is_none_or(|o| o.contains(&t.meta.object_id))
}

fn select(sel: &TrialSelector, ds: &Dataset, key: &str) -> anyhow::Result<Vec<usize>> {
    let objects: BTreeSet<u32> = ds.trials.iter().map(|t| t.meta.object_id).collect();
    if let Some(folder) = &sel.folder {
        if !ds.trials.iter().any(|t| t.folder == *folder) {
            anyhow::bail!("splits.{key}.folder: no trial in folder {folder:?} (folders: train, test)");
        }
    }
    for (j, o) in sel.objects.iter().flatten().enumerate() {
        if !objects.contains(o) {
            anyhow::bail!(
                "splits.{key}.objects[{j}]: object {o} does not exist in the data (objects: {})",
                list(&objects)
            );
        }
    }
    let picked: Vec<usize> = (0..ds.trials.len()).filter(|&i| matches(sel, ds, i)).collect();
    if picked.is_empty() {
        anyhow::bail!("splits.{key}: selects no trial");
    }
    Ok(picked)
}

fn list(objects: &BTreeSet<u32>) -> String {
    objects.iter().map(|o| o.to_string()).collect::<Vec<_>>().join(", ")
}

/// Resolves the spec's splits against the data into folds: one for the named splits, or one
/// per held-out object with `folds`.
pub fn resolve(spec: &SplitsSpec, ds: &Dataset) -> anyhow::Result<Vec<Fold>> {
    match &spec.folds {
        None => {
            let train = select(&spec.train, ds, "train")?;
            let seen = select(&spec.test_seen, ds, "test_seen")?;
            let novel = select(&spec.test_novel, ds, "test_novel")?;
            let mut test: Vec<(usize, Role)> = seen.iter().map(|&i| (i, Role::TestSeen)).collect();
            test.extend(novel.iter().filter(|i| !seen.contains(i)).map(|&i| (i, Role::TestNovel)));
            test.retain(|(i, _)| !train.contains(i));
            test.sort();
            if test.is_empty() {
                anyhow::bail!("splits: every test trial is also a train trial; nothing is left to score");
            }
            Ok(vec![Fold { holdout: None, train, test }])
        }
        Some(folds) => {
            let objects: BTreeSet<u32> = ds.trials.iter().map(|t| t.meta.object_id).collect();
            folds
                .holdout
                .iter()
                .enumerate()
                .map(|(j, &o)| {
                    if !objects.contains(&o) {
                        anyhow::bail!(
                            "splits.folds.holdout[{j}]: object {o} does not exist in the data (objects: {})",
                            list(&objects)
                        );
                    }
                    let (test, train): (Vec<usize>, Vec<usize>) =
                        (0..ds.trials.len()).partition(|&i| ds.trials[i].meta.object_id == o);
                    Ok(Fold { holdout: Some(o), train, test: test.into_iter().map(|i| (i, Role::TestNovel)).collect() })
                })
                .collect()
        }
    }
}
