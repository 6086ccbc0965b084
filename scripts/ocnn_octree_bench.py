#!/usr/bin/env python3
# pip install --no-deps ocnn==2.3.3 && pip install packaging   # keeps the installed torch
"""Baseline for `learner bench`'s `octree_forward_ms` / `octree_forward_backward_ms`: the same
octree extractor (thesis Table 4.1, as common/nets/src/octree_cnn.rs and extractor.rs) in ocnn
2.3.3, on exactly the bench's 128 octrees (batch 64 x 2 stacked frames), on the CPU.

    target/release/learner bench --dump-octrees /tmp/octrees.json
    python3 scripts/ocnn_octree_bench.py /tmp/octrees.json [--repeats N] [--threads 2]

Per frame: depth 4: octree conv 3x3x3 7 -> 32 (no bias), ReLU, max-pool; depth 3: conv 32 -> 64
(no bias), ReLU, max-pool; depth 2 (full): 1x1 conv 64 -> 16 (bias), ReLU, 4x4x4 grid
flattened (1024) -> linear 248, ReLU; proprioception 10 -> linear 8, ReLU. Both frames share
the weights; per observation [visual f0, visual f1, proprio f0, proprio f1] = 512 features.
No batch norm, as ours. Prints one JSON line of medians (ms). Untimed, as ours leaves
`ObsBatch` building out: building the octrees and their input features (`build_ms` is one
pass of it). Run it alternately with `learner bench` and compare medians.
"""
import argparse, json, statistics, sys, time, types

import torch

try:  # ocnn.models.image2shape imports torchvision (compiled against one torch); unused here
    import torchvision  # noqa: F401
except ImportError:
    tv = types.ModuleType("torchvision")
    tv.models = types.ModuleType("torchvision.models")
    tv.models.resnet18 = None
    sys.modules.update({"torchvision": tv, "torchvision.models": tv.models})
import ocnn


def morton_decode(keys, depth):
    """Our Morton keys (common/types/src/octree.rs: x in the lowest bit of each triple) -> [N, 3]."""
    xyz = torch.zeros(keys.shape[0], 3, dtype=torch.long)
    for bit in range(depth):
        for axis in range(3):
            xyz[:, axis] |= ((keys >> (3 * bit + axis)) & 1) << bit
    return xyz


def morton_encode(xyz, depth):
    key = torch.zeros(xyz.shape[0], dtype=torch.long)
    for bit in range(depth):
        for axis in range(3):
            key |= ((xyz[:, axis] >> bit) & 1) << (3 * bit + axis)
    return key


def build(tree, depth, full_depth):
    """One ocnn octree: a point at the centre of each occupied leaf, scaled into [-1, 1],
    carrying the leaf's 7 channels as features (and its normal as the normal)."""
    keys = torch.tensor(tree["keys"], dtype=torch.long)
    feats = torch.tensor(tree["features"], dtype=torch.float32)
    points = (morton_decode(keys, depth).float() + 0.5) * (2.0 / (1 << depth)) - 1.0
    octree = ocnn.octree.Octree(depth=depth, full_depth=full_depth)
    octree.build_octree(ocnn.octree.Points(points, normals=feats[:, :3], features=feats))
    # ocnn orders nodes by its own key (x in the highest bit): map back and compare exactly.
    x, y, z, _ = octree.xyzb(depth, nempty=True)
    ours = morton_encode(torch.stack([x, y, z], 1).long(), depth)
    order = torch.argsort(ours)
    assert torch.equal(ours[order], keys), "occupied leaves differ"
    assert torch.equal(octree.features[depth][order], feats), "leaf features differ"
    nodes = (int(octree.nnum[depth]), int(octree.nnum[depth - 1]))
    assert nodes == (tree["depth4_nodes"], tree["depth3_nodes"]), (nodes, tree)
    return octree


class Extractor(torch.nn.Module):
    def __init__(self, method):
        super().__init__()
        kw = {} if method is None else {"method": method}
        self.conv4 = ocnn.nn.OctreeConv(7, 32, [3], **kw)  # Xavier-uniform, no bias, as ours
        self.conv3 = ocnn.nn.OctreeConv(32, 64, [3], **kw)
        self.pool = ocnn.nn.OctreeMaxPool()
        self.conv1x1 = torch.nn.Linear(64, 16)  # = ocnn.modules.Conv1x1 with bias
        self.fc = torch.nn.Linear(16 * 64, 248)
        self.aux = torch.nn.Linear(10, 8)

    def forward(self, data, octree, vector, batch):
        d = octree.depth
        # ReLU before the max (ocnn's usual order); ours takes the max first, same result.
        x = self.pool(self.conv4(data, octree, d).relu(), octree, d)
        x = self.pool(self.conv3(x, octree, d - 1).relu(), octree, d - 1)
        x = self.conv1x1(x).relu()  # the full depth-2 level: 64 nodes per octree
        x = ocnn.nn.octree2voxel(x, octree, d - 2).flatten(1)  # [octrees, 4*4*4*16]
        v = self.fc(x).relu()
        frames = v.shape[0] // batch  # frame-major -> per observation, frames concatenated
        v = v.view(frames, batch, -1).permute(1, 0, 2).reshape(batch, -1)
        a = self.aux(vector.view(batch, frames, -1)).relu().view(batch, -1)
        return torch.cat([v, a], 1)


def timing(f, warmup, repeats):
    """Median wall ms and mean process CPU ms per call of `f`, after `warmup` calls."""
    for _ in range(warmup):
        f()
    times, cpu0 = [], time.process_time()
    for _ in range(repeats):
        t = time.perf_counter()
        f()
        times.append(1e3 * (time.perf_counter() - t))
    return statistics.median(times), 1e3 * (time.process_time() - cpu0) / repeats


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("octrees", help="JSON from `learner bench --dump-octrees`")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--method", choices=["block_gemm", "explicit_gemm"], default=None,
                    help="ocnn's convolution method (default: ocnn's own, block_gemm on CPU)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    with open(args.octrees) as fh:
        doc = json.load(fh)
    assert doc["order"].startswith("frame-major"), doc["order"]
    depth, full_depth, trees = doc["depth"], doc["full_depth"], doc["octrees"]

    t = time.perf_counter()
    octree = ocnn.octree.merge_octrees([build(tr, depth, full_depth) for tr in trees])
    octree.construct_all_neigh()
    data = octree.get_input_feature("F")  # [depth-4 nodes, 7], zeros at empty nodes
    build_ms = 1e3 * (time.perf_counter() - t)
    vector = torch.tensor([tr["vector"] for tr in trees])  # [frames * batch, 10]
    vector = vector.view(doc["stack"], doc["batch"], -1).transpose(0, 1).contiguous()

    net = Extractor(args.method)
    params = list(net.parameters())
    run = lambda: net(data, octree, vector, doc["batch"])  # noqa: E731
    assert run().shape == (doc["batch"], 512)

    def forward_backward():
        for p in params:
            if p.grad is not None:
                p.grad.zero_()
        run().sum().backward()

    def nograd():
        with torch.no_grad():
            run()

    size = (args.warmup, max(args.repeats, 1))
    fwd, fwd_nograd, fwd_bwd = (timing(f, *size) for f in (run, nograd, forward_backward))
    n = len(trees)
    print(json.dumps({
        "ocnn_version": ocnn.__version__,
        "torch_version": torch.__version__,
        "threads": torch.get_num_threads(),
        "conv_method": net.conv4.method,
        "octrees": n,
        "depth4_nodes_per_octree": int(octree.nnum[depth]) / n,
        "depth3_nodes_per_octree": int(octree.nnum[depth - 1]) / n,
        "build_ms": build_ms,
        "forward_ms": fwd[0],
        "forward_nograd_ms": fwd_nograd[0],
        "forward_backward_ms": fwd_bwd[0],
        # As `learner bench`: on a shared machine, cpu / threads is closer to idle wall time.
        "cpu_ms_per_call": {"forward": fwd[1], "forward_nograd": fwd_nograd[1],
                            "forward_backward": fwd_bwd[1]},
    }))


if __name__ == "__main__":
    main()
