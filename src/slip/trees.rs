//! A fitted forest's trees as flat arrays: what a slip forest predicts with and what its file
//! keeps ([`super::store`]), so that loading a forest reads its trees instead of refitting.
//!
//! Nodes are laid out tree by tree in preorder: a split node's left child follows it, its
//! right child is at `right`. A sample goes left when `x[feature] < value` (biosphere's rule,
//! NaN going right); a leaf's `value` is its slip fraction. The forest's probability is the
//! trees' leaf values summed in tree order from 0 and divided by the tree count, the
//! operations biosphere performs, so predictions are bit-identical to the fitted forest's.

use biosphere::{DecisionTreeNode, RandomForest};

/// `feature` of a leaf.
pub const LEAF: u32 = u32::MAX;

/// One node (16 bytes: a tree walk reads one cache line per two levels at worst).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Node {
    value: f64,
    feature: u32,
    right: u32,
}

/// A forest's trees, flat (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct Trees {
    nodes: Vec<Node>,
    roots: Vec<u32>,
}

/// The arrays a [`Trees`] is saved as: per node its feature ([`LEAF`] for a leaf), value and
/// right child (0 for a leaf), and the first node of every tree.
#[derive(Debug, Clone, PartialEq)]
pub struct TreeArrays {
    /// Split feature per node, [`LEAF`] for leaves.
    pub feature: Vec<u32>,
    /// Threshold per split node, slip fraction per leaf.
    pub value: Vec<f64>,
    /// Right child per split node, 0 per leaf.
    pub right: Vec<u32>,
    /// First node of every tree.
    pub roots: Vec<u32>,
}

impl Trees {
    /// The trees of a fitted biosphere forest.
    pub fn from_forest(forest: &RandomForest) -> Self {
        let mut nodes = Vec::new();
        let mut roots = Vec::with_capacity(forest.trees().len());
        for tree in forest.trees() {
            roots.push(index(nodes.len()));
            flatten(tree.root(), &mut nodes);
        }
        Trees { nodes, roots }
    }

    /// Number of trees.
    pub fn len(&self) -> usize {
        self.roots.len()
    }

    /// Whether there is no tree.
    pub fn is_empty(&self) -> bool {
        self.roots.is_empty()
    }

    /// Slip probability of one sample: the mean of its leaves' values.
    pub fn proba(&self, x: &[f64]) -> f64 {
        let mut sum = 0.0;
        for &root in &self.roots {
            let mut i = root as usize;
            loop {
                let n = &self.nodes[i];
                if n.feature == LEAF {
                    sum += n.value;
                    break;
                }
                i = if x[n.feature as usize] < n.value { i + 1 } else { n.right as usize };
            }
        }
        sum / self.roots.len() as f64
    }

    /// The arrays to save.
    pub fn to_arrays(&self) -> TreeArrays {
        TreeArrays {
            feature: self.nodes.iter().map(|n| n.feature).collect(),
            value: self.nodes.iter().map(|n| n.value).collect(),
            right: self.nodes.iter().map(|n| n.right).collect(),
            roots: self.roots.clone(),
        }
    }

    /// Trees from saved arrays over `n_features` features, checked so that every walk ends
    /// at a leaf inside its tree.
    pub fn from_arrays(a: TreeArrays, n_features: usize) -> Result<Self, String> {
        let n = a.feature.len();
        if a.value.len() != n || a.right.len() != n {
            return Err(format!("{n} node features but {} values and {} right children", a.value.len(), a.right.len()));
        }
        if a.roots.is_empty()
            || a.roots[0] != 0
            || a.roots.windows(2).any(|w| w[0] >= w[1])
            || a.roots.last().is_some_and(|&r| r as usize >= n)
        {
            return Err(format!("tree roots must rise from 0 below the {n} nodes"));
        }
        let mut nodes = Vec::with_capacity(n);
        for (t, &root) in a.roots.iter().enumerate() {
            let end = a.roots.get(t + 1).map_or(n, |&r| r as usize);
            for i in root as usize..end {
                let (feature, right) = (a.feature[i], a.right[i]);
                let split_ok = (feature as usize) < n_features
                    && i + 1 < end
                    && (right as usize) > i + 1
                    && (right as usize) < end;
                if feature != LEAF && !split_ok {
                    return Err(format!("node {i} of tree {t}: feature {feature} of {n_features}, right child {right}, tree nodes {root}..{end}"));
                }
                nodes.push(Node { value: a.value[i], feature, right: if feature == LEAF { 0 } else { right } });
            }
        }
        Ok(Trees { nodes, roots: a.roots })
    }
}

fn index(i: usize) -> u32 {
    u32::try_from(i).expect("slip forest: more than 2^32 nodes")
}

/// Appends `node` and its subtree in preorder.
fn flatten(node: &DecisionTreeNode, out: &mut Vec<Node>) {
    match (node.feature_index, &node.left_child, &node.right_child) {
        (Some(feature), Some(left), Some(right)) => {
            let at = out.len();
            out.push(Node {
                value: node.feature_value.expect("a split node has a threshold"),
                feature: index(feature),
                right: 0,
            });
            flatten(left, out);
            out[at].right = index(out.len());
            flatten(right, out);
        }
        _ => out.push(Node { value: node.label.expect("a leaf has a label"), feature: LEAF, right: 0 }),
    }
}
