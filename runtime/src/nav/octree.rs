//! OctoMap's binary tree encoding: the body of a `.bt` file, from a set of occupied leaf cells.
//!
//! An OctoMap `OcTree` has 16 levels below its root; a leaf cell is addressed by a key of 16 bits per
//! axis, and the child a key takes below a node at depth d (the root is depth 0) is
//! `x_b + 2 y_b + 4 z_b` with b = 15 - d the key bit of that level. The encoding walks the tree depth
//! first, children in index order; each node it visits is two bytes, two bits per child (child i at bits
//! 2i, 2i + 1 of a little-endian `u16`, children 0..3 in the first byte): `00` no child, `01` (bit 2i set)
//! a free leaf, `10` (bit 2i + 1 set) an occupied leaf, `11` an inner node, whose own two bytes follow
//! after its parent's, in child order. Only occupied leaves come in here, so `01` never occurs.
//!
//! Pruned as liboctomap's `writeBinary` prunes before it writes: an inner node whose eight children are
//! all occupied leaves becomes an occupied leaf itself, from the bottom up, except the root, which
//! liboctomap never prunes.

/// Levels below the root.
pub(super) const TREE_DEPTH: u32 = 16;

/// The tree in bytes, and what it holds.
pub(super) struct Encoded {
    pub bytes: Vec<u8>,
    /// Every node: the root, inner nodes and leaves (what the `size` line of a `.bt` says).
    pub nodes: usize,
    /// Occupied leaves after pruning.
    pub leaves: usize,
}

enum Node {
    Leaf,
    Inner(Box<[Option<Node>; 8]>),
}

/// The depth-first (child index) order of a key: its bits interleaved from the top level down.
pub(super) fn morton(key: [u16; 3]) -> u64 {
    let mut code = 0u64;
    for b in (0..TREE_DEPTH).rev() {
        let bit = |a: usize| ((key[a] >> b) & 1) as u64;
        code = (code << 3) | bit(0) | (bit(1) << 1) | (bit(2) << 2);
    }
    code
}

/// Encodes the occupied cells given as [`morton`] codes (any order, duplicates allowed). No cells: no
/// tree, no bytes, as liboctomap writes an empty tree.
pub(super) fn encode(mut codes: Vec<u64>) -> Encoded {
    codes.sort_unstable();
    codes.dedup();
    let mut out = Encoded {
        bytes: Vec::new(),
        nodes: 0,
        leaves: 0,
    };
    if codes.is_empty() {
        return out;
    }
    let root = build(&codes, 0);
    write(&root, &mut out);
    out
}

/// The subtree of a node at `depth` over its cells' codes (sorted, distinct, sharing the path to it).
fn build(codes: &[u64], depth: u32) -> Node {
    if depth == TREE_DEPTH {
        return Node::Leaf;
    }
    let shift = 3 * (TREE_DEPTH - 1 - depth);
    let mut children: [Option<Node>; 8] = Default::default();
    let mut rest = codes;
    while let Some(&first) = rest.first() {
        let child = (first >> shift) & 7;
        let n = rest.partition_point(|c| (c >> shift) & 7 == child);
        children[child as usize] = Some(build(&rest[..n], depth + 1));
        rest = &rest[n..];
    }
    if depth > 0 && children.iter().all(|c| matches!(c, Some(Node::Leaf))) {
        Node::Leaf
    } else {
        Node::Inner(Box::new(children))
    }
}

fn write(node: &Node, out: &mut Encoded) {
    out.nodes += 1;
    let Node::Inner(children) = node else {
        out.leaves += 1;
        return;
    };
    let mut bits = 0u16;
    for (i, c) in children.iter().enumerate() {
        let code = match c {
            None => 0b00,
            Some(Node::Leaf) => 0b10,
            Some(Node::Inner(_)) => 0b11,
        };
        bits |= code << (2 * i);
    }
    out.bytes.extend_from_slice(&bits.to_le_bytes());
    for c in children.iter().flatten() {
        match c {
            Node::Inner(_) => write(c, out),
            Node::Leaf => {
                out.nodes += 1;
                out.leaves += 1;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn child_order_follows_the_key_bits_from_the_top() {
        // Key bit 15 of x picks child 1 of the root, of y child 2, of z child 4.
        assert_eq!(morton([1 << 15, 0, 0]) >> 45, 1);
        assert_eq!(morton([0, 1 << 15, 0]) >> 45, 2);
        assert_eq!(morton([0, 0, 1 << 15]) >> 45, 4);
        assert_eq!(morton([1, 1, 1]), 7);
    }

    #[test]
    fn one_cell_is_a_chain_of_sixteen_nodes_and_a_leaf() {
        let e = encode(vec![morton([0, 0, 0])]);
        assert_eq!((e.nodes, e.leaves), (17, 1));
        // 15 inner nodes above the parent of the leaf, each with child 0 inner (11), then the leaf's
        // parent with child 0 an occupied leaf (10).
        let mut want = [0b11, 0].repeat(15);
        want.extend([0b10, 0]);
        assert_eq!(e.bytes, want);
        assert_eq!(encode(Vec::new()).bytes, Vec::<u8>::new());
    }

    #[test]
    fn eight_siblings_prune_to_one_leaf_and_seven_do_not() {
        let block: Vec<u64> = (0..8u16)
            .map(|i| morton([i & 1, (i >> 1) & 1, (i >> 2) & 1]))
            .collect();
        let e = encode(block.clone());
        assert_eq!((e.nodes, e.leaves), (16, 1));
        assert_eq!(&e.bytes[28..], &[0b10, 0]);
        let e = encode(block[..7].to_vec());
        assert_eq!((e.nodes, e.leaves), (16 + 7, 7));
        // The last node's children 0..6 are occupied leaves: 10 in each pair, child 7 absent.
        assert_eq!(&e.bytes[30..], &[0b1010_1010, 0b0010_1010]);
    }
}
