#[allow(dead_code)]
mod octree_bench;

fn main() {}
