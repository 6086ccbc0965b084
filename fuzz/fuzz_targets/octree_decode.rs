//! `Octree::decode` on arbitrary bytes: never panics, and an accepted encoding is a valid
//! tree that re-encodes to exactly the same bytes.
#![no_main]

use types::octree::{Octree, Precision};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(tree) = Octree::decode(data) {
        tree.validate().expect("decode returns only valid trees");
        let precision = if data[0] == 1 {
            Precision::F16
        } else {
            Precision::F32
        };
        assert_eq!(tree.encode_with(precision), data, "re-encoding differs");
    }
});
