//! Primal network simplex for the transportation problem (sources = rows, sinks = columns),
//! with an artificial root, a strongly feasible spanning tree (Cunningham's leaving-arc rule,
//! which prevents cycling on degenerate pivots) and block-search pricing.

/// Tree arcs are either real (`i -> j`, id `i * m + j`) or artificial (node <-> root).
const ARTIFICIAL: usize = usize::MAX;
const NONE: usize = usize::MAX;

#[derive(Debug)]
pub(crate) struct Solution {
    /// `(row, col, flow)` of the basic real arcs with positive flow.
    pub flows: Vec<(usize, usize, f64)>,
    /// Potentials: reduced cost of arc (i, j) is `c_ij - u_i - v_j`.
    pub u: Vec<f64>,
    pub v: Vec<f64>,
    pub pivots: u64,
    pub converged: bool,
    /// Mass left on artificial arcs (infeasible if not ~0).
    pub artificial_flow: f64,
}

struct Tree {
    parent: Vec<usize>,
    pred: Vec<usize>,   // arc id to the parent (ARTIFICIAL for root arcs)
    pred_up: Vec<bool>, // the arc points from the node to its parent
    flow: Vec<f64>,     // flow on the arc to the parent
    depth: Vec<u32>,
    first_child: Vec<usize>,
    next_sib: Vec<usize>,
    prev_sib: Vec<usize>,
    pi: Vec<f64>,
}

impl Tree {
    fn unlink(&mut self, x: usize) {
        let (p, prev, next) = (self.parent[x], self.prev_sib[x], self.next_sib[x]);
        if prev != NONE {
            self.next_sib[prev] = next;
        } else if p != NONE {
            self.first_child[p] = next;
        }
        if next != NONE {
            self.prev_sib[next] = prev;
        }
        self.prev_sib[x] = NONE;
        self.next_sib[x] = NONE;
    }

    fn link(&mut self, x: usize, p: usize) {
        self.parent[x] = p;
        let head = self.first_child[p];
        self.next_sib[x] = head;
        self.prev_sib[x] = NONE;
        if head != NONE {
            self.prev_sib[head] = x;
        }
        self.first_child[p] = x;
    }
}

/// Solves min sum c_ij x_ij, x >= 0, row sums a, column sums b (sum a == sum b).
pub(crate) fn solve(
    cost: &[f64],
    n: usize,
    m: usize,
    a: &[f64],
    b: &[f64],
    max_pivots: u64,
) -> Solution {
    let nodes = n + m;
    let root = nodes;
    let max_cost = cost.iter().fold(0.0f64, |acc, &c| acc.max(c.abs()));
    let art = (max_cost + 1.0) * (nodes as f64);
    let mut t = Tree {
        parent: vec![NONE; nodes + 1],
        pred: vec![ARTIFICIAL; nodes + 1],
        pred_up: vec![false; nodes + 1],
        flow: vec![0.0; nodes + 1],
        depth: vec![1; nodes + 1],
        first_child: vec![NONE; nodes + 1],
        next_sib: vec![NONE; nodes + 1],
        prev_sib: vec![NONE; nodes + 1],
        pi: vec![0.0; nodes + 1],
    };
    t.depth[root] = 0;
    // Convention (LEMON's): arc u -> w is tight when c + pi_u - pi_w = 0.
    for node in (0..nodes).rev() {
        t.link(node, root);
        if node < n {
            t.pred_up[node] = true; // source -> root carries its supply
            t.flow[node] = a[node];
            t.pi[node] = -art;
        } else {
            t.pred_up[node] = false; // root -> sink carries its demand
            t.flow[node] = b[node - n];
            t.pi[node] = art;
        }
    }
    let arcs = n * m;
    let block = ((arcs as f64).sqrt().ceil() as usize).max(10);
    // Entering only below -tol: float noise in the potentials must not drive pivots.
    let tol = 1e-14 * (max_cost + 1.0) * 16.0;
    let mut next_arc = 0usize;
    let mut pivots = 0u64;
    let mut path: Vec<usize> = Vec::new();
    let mut stack: Vec<usize> = Vec::new();
    let mut converged = false;
    while pivots < max_pivots {
        // Block search pricing: the most negative reduced cost in the first block that has one.
        let mut best = -tol;
        let mut best_arc = NONE;
        let mut scanned = 0usize;
        let mut e = next_arc;
        let (mut i, mut j) = (e / m, e % m);
        let mut pi_i = t.pi[i];
        let mut in_block = 0usize;
        while scanned < arcs {
            let rc = cost[e] + pi_i - t.pi[n + j];
            if rc < best {
                best = rc;
                best_arc = e;
            }
            scanned += 1;
            in_block += 1;
            e += 1;
            j += 1;
            if j == m {
                j = 0;
                i += 1;
                if e == arcs {
                    e = 0;
                    i = 0;
                }
                pi_i = t.pi[i];
            }
            if in_block == block {
                if best_arc != NONE {
                    break;
                }
                in_block = 0;
            }
        }
        if best_arc == NONE {
            converged = true;
            break;
        }
        next_arc = e;
        pivots += 1;
        let (s, w) = (best_arc / m, n + best_arc % m);
        // Join node of the cycle.
        let (mut p, mut q) = (s, w);
        while p != q {
            if t.depth[p] >= t.depth[q] {
                p = t.parent[p];
            } else {
                q = t.parent[q];
            }
        }
        let join = p;
        // Leaving arc: minimum decreasing flow; ties go to the last arc along the cycle
        // (oriented join -> s -> w -> join), which keeps the tree strongly feasible.
        let mut delta = f64::INFINITY;
        let mut u_out = NONE;
        let mut out_on_source_side = true;
        let mut x = s;
        while x != join {
            if t.pred_up[x] && t.flow[x] < delta {
                delta = t.flow[x];
                u_out = x;
            }
            x = t.parent[x];
        }
        x = w;
        while x != join {
            if !t.pred_up[x] && t.flow[x] <= delta {
                delta = t.flow[x];
                u_out = x;
                out_on_source_side = false;
            }
            x = t.parent[x];
        }
        if u_out == NONE {
            break; // unbounded: cannot happen with artificial arcs; stop unconverged
        }
        // Push delta around the cycle.
        if delta > 0.0 {
            x = s;
            while x != join {
                t.flow[x] += if t.pred_up[x] { -delta } else { delta };
                x = t.parent[x];
            }
            x = w;
            while x != join {
                t.flow[x] += if t.pred_up[x] { delta } else { -delta };
                x = t.parent[x];
            }
        }
        // Re-hang the subtree cut off at u_out from the entering arc's endpoint on its side.
        let (u_in, v_in) = if out_on_source_side { (s, w) } else { (w, s) };
        path.clear();
        x = u_in;
        loop {
            path.push(x);
            if x == u_out {
                break;
            }
            x = t.parent[x];
        }
        // Unlink the whole path first, while its parent pointers still hold.
        for &y in &path {
            t.unlink(y);
        }
        // Reverse the parent pointers along u_in ... u_out.
        let mut carry = (t.pred[u_in], t.pred_up[u_in], t.flow[u_in]);
        for k in 1..path.len() {
            let (child, node) = (path[k - 1], path[k]);
            let next_carry = (t.pred[node], t.pred_up[node], t.flow[node]);
            t.pred[node] = carry.0;
            t.pred_up[node] = !carry.1;
            t.flow[node] = carry.2;
            t.link(node, child);
            carry = next_carry;
        }
        t.pred[u_in] = best_arc;
        t.pred_up[u_in] = u_in == s;
        t.flow[u_in] = delta;
        t.link(u_in, v_in);
        // Potentials and depths of the moved subtree.
        let shift = if u_in == s { -best } else { best };
        stack.clear();
        stack.push(u_in);
        while let Some(y) = stack.pop() {
            t.pi[y] += shift;
            t.depth[y] = t.depth[t.parent[y]] + 1;
            let mut c = t.first_child[y];
            while c != NONE {
                stack.push(c);
                c = t.next_sib[c];
            }
        }
    }
    let mut flows = Vec::new();
    let mut artificial_flow = 0.0;
    for node in 0..nodes {
        let f = t.flow[node];
        if t.pred[node] == ARTIFICIAL {
            artificial_flow += f.abs();
        } else if f > 0.0 {
            let e = t.pred[node];
            flows.push((e / m, e % m, f));
        }
    }
    flows.sort_unstable_by_key(|&(i, j, _)| (i, j));
    // Reduced cost c + pi_i - pi_j = c - u_i - v_j with u = -pi_i, v = pi_j.
    let u = t.pi[..n].iter().map(|p| -p).collect();
    let v = t.pi[n..nodes].to_vec();
    Solution {
        flows,
        u,
        v,
        pivots,
        converged,
        artificial_flow,
    }
}
