mod metrics;
mod plot;
fn main() {}
