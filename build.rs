// Same as replay's: find libtorch when a whole-workspace build links it into this binary.
include!("replay/build.rs");
