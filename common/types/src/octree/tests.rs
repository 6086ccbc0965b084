use proptest::prelude::*;

use super::structure::{neighbours, Structure};
use super::*;

const V: Volume = Volume::OBSERVATION;

/// Reference features of the leaf `key`, computed directly from the definition.
/// Also returns the length of the mean normal (normalising a near-zero mean is ill-conditioned).
fn naive_features(
    key: u16,
    pts: &[[f32; 3]],
    nrm: &[[f32; 3]],
    col: &[[f32; 3]],
) -> Option<([f32; CHANNELS], f64)> {
    let idx: Vec<usize> = (0..pts.len())
        .filter(|&i| V.leaf_of(pts[i]).map(morton_encode) == Some(key))
        .collect();
    if idx.is_empty() {
        return None;
    }
    let n = idx.len() as f64;
    let mean = |a: &[[f32; 3]], c: usize| idx.iter().map(|&i| a[i][c] as f64).sum::<f64>() / n;
    let mut normal = [mean(nrm, 0), mean(nrm, 1), mean(nrm, 2)];
    let len = normal.iter().map(|v| v * v).sum::<f64>().sqrt();
    normal = if len > 1e-6 {
        normal.map(|v| v / len)
    } else {
        [0.0; 3]
    };
    let leaf = morton_decode(key);
    let scale = RESOLUTION as f64 / V.edge as f64;
    let mut d = 0.0;
    for a in 0..3 {
        let units = (mean(pts, a) - V.min[a] as f64) * scale;
        d += (units - leaf[a] as f64 - 0.5) * normal[a];
    }
    d *= 2.0 / 3f64.sqrt();
    let f = [
        normal[0],
        normal[1],
        normal[2],
        d,
        mean(col, 0),
        mean(col, 1),
        mean(col, 2),
    ];
    Some((f.map(|v| v as f32), len))
}

/// Points, unit normals and colours.
type Cloud = (Vec<[f32; 3]>, Vec<[f32; 3]>, Vec<[f32; 3]>);

fn cloud() -> impl Strategy<Value = Cloud> {
    (1usize..300).prop_flat_map(|n| {
        let p = prop::collection::vec(prop::array::uniform3(0.0f32..1.0), n);
        let nrm = prop::collection::vec(prop::array::uniform3(-1.0f32..1.0), n);
        let col = prop::collection::vec(prop::array::uniform3(0.0f32..1.0), n);
        (p, nrm, col).prop_map(|(p, nrm, col)| {
            // Clustered points (several per leaf) inside the volume, a few outside it.
            let pts = p
                .iter()
                .map(|u| [0.28 + 0.12 * u[0], -0.21 + 0.1 * u[1], -0.29 + 0.1 * u[2]])
                .collect();
            let nrm = nrm
                .iter()
                .map(|v| {
                    let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt().max(1e-3);
                    [v[0] / l, v[1] / l, v[2] / l]
                })
                .collect();
            (pts, nrm, col)
        })
    })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]

    #[test]
    fn construction_matches_definition((pts, nrm, col) in cloud()) {
        let tree = Octree::from_points(&V, &pts, &nrm, Some(&col));
        prop_assert!(tree.validate().is_ok(), "{:?}", tree.validate());
        // Every point inside the volume lies in a stored leaf, and that leaf's box contains it.
        for p in pts.iter().filter(|p| V.contains(**p)) {
            let leaf = V.leaf_of(*p).unwrap();
            prop_assert!(tree.find(morton_encode(leaf)).is_some());
            let u = V.to_leaf_units(*p);
            for a in 0..3 {
                prop_assert!(u[a] >= leaf[a] as f32 - 1e-4 && u[a] <= leaf[a] as f32 + 1.0 + 1e-4);
            }
        }
        let inside = pts.iter().any(|p| V.contains(*p));
        for (k, f) in tree.keys.iter().zip(&tree.features) {
            match naive_features(*k, &pts, &nrm, &col) {
                Some((expected, len)) => for c in (if len > 0.01 { 0 } else { 4 })..CHANNELS {
                    prop_assert!((f[c] - expected[c]).abs() < 1e-3, "leaf {k} ch {c}: {} vs {}", f[c], expected[c]);
                },
                None => {
                    // Only the empty-cloud leaf may hold no point.
                    prop_assert!(!inside);
                    prop_assert_eq!(*f, [0.0; CHANNELS]);
                }
            }
        }
    }

    #[test]
    fn encode_decode_round_trip((pts, nrm, col) in cloud()) {
        let tree = Octree::from_points(&V, &pts, &nrm, Some(&col));
        let exact = Octree::decode(&tree.encode_with(Precision::F32)).unwrap();
        prop_assert_eq!(&exact, &tree);
        let bytes = tree.encode();
        prop_assert_eq!(bytes.len(), encoding::encoded_len(tree.len(), Precision::F16));
        prop_assert_eq!(bytes.len(), 4 + 16 * tree.len());
        let half = Octree::decode(&bytes).unwrap();
        prop_assert_eq!(&half.keys, &tree.keys);
        for (a, b) in half.features.iter().zip(&tree.features) {
            for c in 0..CHANNELS {
                prop_assert!((a[c] - b[c]).abs() <= 5e-4, "{} vs {}", a[c], b[c]);
            }
        }
        // Re-encoding a decoded tree is stable.
        prop_assert_eq!(half.encode(), bytes);
    }

    #[test]
    fn decode_never_panics(bytes in prop::collection::vec(any::<u8>(), 0..200)) {
        let _ = Octree::decode(&bytes);
    }
}

#[test]
fn morton_round_trip_and_order() {
    for k in 0..LEAF_COUNT as u16 {
        assert_eq!(morton_encode(morton_decode(k)), k);
    }
    assert_eq!(morton_encode([1, 0, 0]), 1);
    assert_eq!(morton_encode([0, 1, 0]), 2);
    assert_eq!(morton_encode([0, 0, 1]), 4);
    assert_eq!(morton_encode([2, 0, 0]), 8);
    assert_eq!(morton_encode([15, 15, 15]), 4095);
}

#[test]
fn empty_cloud_is_one_centre_leaf() {
    let outside = [[0.0, 0.0, 0.0]];
    let tree = Octree::from_points(&V, &outside, &[[0.0, 0.0, 1.0]], None);
    assert_eq!(tree.keys, vec![morton_encode([8, 8, 8])]);
    assert_eq!(tree.features, vec![[0.0; CHANNELS]]);
    assert!(tree.validate().is_ok());
}

#[test]
fn displacement_of_a_plane_through_the_leaf() {
    // Points on the plane z = leaf bottom + 0.75 leaf edge, normal +z: d = (2/sqrt 3) * 0.25.
    let leaf = V.leaf_edge();
    let z = V.min[2] + 3.0 * leaf + 0.75 * leaf;
    let pts: Vec<[f32; 3]> = (0..4)
        .map(|i| {
            [
                V.min[0] + (2.2 + 0.2 * i as f32) * leaf,
                V.min[1] + 5.5 * leaf,
                z,
            ]
        })
        .collect();
    let tree = Octree::from_points(&V, &pts, &[[0.0, 0.0, 1.0]; 4], Some(&[[0.2, 0.4, 0.6]; 4]));
    assert_eq!(tree.keys, vec![morton_encode([2, 5, 3])]);
    let f = tree.features[0];
    assert!((f[3] - 0.5 / 3f32.sqrt()).abs() < 1e-4, "d = {}", f[3]);
    assert_eq!(&f[..3], &[0.0, 0.0, 1.0]);
    assert!((f[4] - 0.2).abs() < 1e-6 && (f[6] - 0.6).abs() < 1e-6);
}

#[test]
fn validate_names_the_problem() {
    let good = Octree {
        keys: vec![3, 9],
        features: vec![[0.0, 0.0, 1.0, 0.1, 0.5, 0.5, 0.5]; 2],
    };
    assert!(good.validate().is_ok());
    let mut t = good.clone();
    t.keys = vec![9, 3];
    assert!(matches!(
        t.validate(),
        Err(OctreeError::KeysNotIncreasing { index: 1, .. })
    ));
    t.keys = vec![3, 5000];
    assert!(matches!(
        t.validate(),
        Err(OctreeError::KeyOutOfRange { key: 5000, .. })
    ));
    let mut t = good.clone();
    t.features[1][5] = f32::NAN;
    assert!(t.validate().unwrap_err().to_string().contains("`g`"));
    t.features[1][5] = 1.5;
    assert!(matches!(
        t.validate(),
        Err(OctreeError::ColorOutOfRange { channel: "g", .. })
    ));
    let mut t = good.clone();
    t.features[0][0] = 1.0;
    assert!(matches!(
        t.validate(),
        Err(OctreeError::NormalTooLong { index: 0, .. })
    ));
    let mut t = good.clone();
    t.features[0][3] = -1.2;
    assert!(matches!(
        t.validate(),
        Err(OctreeError::DisplacementOutOfRange { .. })
    ));
    let mut t = good.clone();
    t.features.pop();
    assert!(matches!(
        t.validate(),
        Err(OctreeError::LengthMismatch { .. })
    ));
    assert_eq!(Octree::default().validate(), Err(OctreeError::Empty));
}

#[test]
fn decode_rejects_malformed_bytes() {
    let tree = Octree {
        keys: vec![3, 9],
        features: vec![[0.0, 0.0, 1.0, 0.1, 0.5, 0.5, 0.5]; 2],
    };
    let bytes = tree.encode();
    assert!(Octree::decode(&bytes[..bytes.len() - 1]).is_err());
    let mut b = bytes.clone();
    b[0] = 7;
    assert!(Octree::decode(&b).is_err());
    let mut b = bytes.clone();
    b[1] = 4;
    assert!(Octree::decode(&b).is_err());
    // Swap the two keys: decoding validates and rejects the order.
    let mut b = bytes.clone();
    b.swap(4, 6);
    assert!(matches!(
        Octree::decode(&b),
        Err(OctreeError::KeysNotIncreasing { .. })
    ));
    assert!(Octree::decode(&[]).is_err());
}

#[test]
fn structure_groups_children_and_marks_empty_siblings() {
    // Leaves (0,0,0), (1,0,0) share a depth-3 parent; (15,15,15) is alone in its branch.
    let keys = vec![
        morton_encode([0, 0, 0]),
        morton_encode([1, 0, 0]),
        morton_encode([15, 15, 15]),
    ];
    let features: Vec<[f32; CHANNELS]> = (0..3)
        .map(|i| [0.0, 0.0, 1.0, 0.0, 0.1 * (i + 1) as f32, 0.0, 0.0])
        .collect();
    let tree = Octree { keys, features };
    let s = Structure::of(&tree);
    // Two occupied depth-2 nodes -> 16 depth-3 nodes; two occupied depth-3 nodes -> 16 leaves.
    assert_eq!(s.depth3.len(), 16);
    assert_eq!(s.depth3_parent, vec![0, 63]);
    assert_eq!(s.depth3_occupied.iter().filter(|o| **o).count(), 2);
    assert_eq!(s.depth4.len(), 16);
    assert_eq!(s.depth4_parent.len(), 2);
    assert_eq!(s.depth3[s.depth4_parent[0] as usize], 0);
    assert_eq!(s.depth3[s.depth4_parent[1] as usize], 511);
    assert_eq!(s.depth4_leaf[0], Some(0));
    assert_eq!(s.depth4_leaf[1], Some(1));
    assert!(s.depth4_leaf[2..15].iter().all(|l| l.is_none()));
    assert_eq!(s.depth4_leaf[15], Some(2));
    let f = tree.depth4_features(&s);
    assert_eq!(f[1][4], 0.2);
    assert_eq!(f[5], [0.0; CHANNELS]);
    assert!(s.depth4.windows(2).all(|w| w[0] < w[1]));

    let mut dense = vec![0.0; CHANNELS * LEAF_COUNT];
    tree.to_dense(&mut dense);
    assert_eq!(dense[4 * LEAF_COUNT + 1], 0.2); // channel r, cell x = 1
    assert_eq!(dense[2 * LEAF_COUNT + 4095], 1.0); // channel nz, cell (15, 15, 15)
}

#[test]
fn neighbour_table_finds_adjacent_nodes() {
    let keys: Vec<u16> = {
        let mut k = vec![
            morton_encode([1, 1, 1]),
            morton_encode([2, 1, 1]),
            morton_encode([1, 1, 0]),
        ];
        k.sort();
        k
    };
    let table = neighbours(&keys, 4);
    let centre = keys.binary_search(&morton_encode([1, 1, 1])).unwrap();
    let row = table[centre];
    assert_eq!(row[13], centre as i32); // itself
    assert_eq!(
        row[14],
        keys.binary_search(&morton_encode([2, 1, 1])).unwrap() as i32
    ); // dx = +1
    assert_eq!(
        row[4],
        keys.binary_search(&morton_encode([1, 1, 0])).unwrap() as i32
    ); // dz = -1
    assert_eq!(row.iter().filter(|v| **v >= 0).count(), 3);
    // Border: (1,1,0) has no dz = -1 neighbours.
    let low = keys.binary_search(&morton_encode([1, 1, 0])).unwrap();
    assert!(table[low][..9].iter().all(|v| *v == -1));
}
