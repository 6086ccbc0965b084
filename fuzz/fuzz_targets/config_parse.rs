//! `TrainConfig::parse` on arbitrary UTF-8: never panics, and an accepted config
//! serialises to TOML that parses back to the same config.
#![no_main]

use types::config::train::TrainConfig;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|text: &str| {
    if let Ok(cfg) = TrainConfig::parse(text) {
        let again = toml::to_string(&cfg).expect("an accepted config serialises");
        let back =
            TrainConfig::parse(&again).unwrap_or_else(|e| panic!("re-parse failed: {e}\n{again}"));
        assert_eq!(back, cfg, "TOML round trip");
    }
});
