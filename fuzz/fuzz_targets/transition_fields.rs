//! Structure-aware: sequences of well-formed protobuf transitions with fuzzer-chosen field
//! values (shapes, keys, non-finite numbers, versions, frame references), so validation
//! and resolution are exercised beyond what random protobuf bytes reach.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let mut u = arbitrary::Unstructured::new(data);
    if let Ok(transitions) = lunar_grasp_fuzz::arbitrary_wire::transitions(&mut u) {
        lunar_grasp_fuzz::check_transitions(&transitions);
    }
});
