//! Arbitrary bytes as an `InsertRequest`, a `Transition` and a `Batch`: protobuf decoding,
//! then validation into domain types, frame-reference resolution and round trips.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| lunar_grasp_fuzz::check_wire_bytes(data));
