//! Training metrics under Stable-Baselines3's names, written as TensorBoard event files and as
//! a CSV with the same columns (`progress.csv`, as SB3's CSV logger writes it).
//!
//! TensorBoard files are TFRecord-framed `Event` protobufs: each record is
//! `u64 len | u32 masked_crc32c(len) | data | u32 masked_crc32c(data)` (little endian).

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use anyhow::Context;
use prost::Message;

/// The metric names users know from Stable-Baselines3's off-policy algorithms (plus per-stage rates).
pub const METRICS: &[&str] = &[
    "rollout/ep_rew_mean",
    "rollout/ep_len_mean",
    "rollout/success_rate",
    "rollout/reach_rate",
    "rollout/touch_rate",
    "rollout/grasp_rate",
    "rollout/lift_rate",
    "time/fps",
    "time/episodes",
    "time/total_timesteps",
    "train/actor_loss",
    "train/critic_loss",
    "train/ent_coef",
    "train/ent_coef_loss",
    "train/learning_rate",
    "train/n_updates",
    "train/q_pi_mean",
    "train/std",
    "train/entropy",
    "train/action_saturation",
    "train/mean_action_saturation",
    "train/demo_fraction",
    "train/bc_loss",
    "train/bc_kept",
    "train/teacher_mse",
    "eval/mean_reward",
    "eval/mean_ep_length",
    "eval/success_rate",
    "eval/reach_rate",
    "eval/touch_rate",
    "eval/grasp_rate",
    "eval/lift_rate",
];

#[derive(Clone, PartialEq, Message)]
struct Event {
    #[prost(double, tag = "1")]
    wall_time: f64,
    #[prost(int64, tag = "2")]
    step: i64,
    #[prost(string, optional, tag = "3")]
    file_version: Option<String>,
    #[prost(message, optional, tag = "5")]
    summary: Option<Summary>,
}

#[derive(Clone, PartialEq, Message)]
struct Summary {
    #[prost(message, repeated, tag = "1")]
    value: Vec<SummaryValue>,
}

#[derive(Clone, PartialEq, Message)]
struct SummaryValue {
    #[prost(string, tag = "1")]
    tag: String,
    #[prost(float, optional, tag = "2")]
    simple_value: Option<f32>,
}

fn masked_crc(data: &[u8]) -> u32 {
    let crc = crc32c::crc32c(data);
    crc.rotate_right(15).wrapping_add(0xa282_ead8)
}

fn write_record(out: &mut impl Write, data: &[u8]) -> std::io::Result<()> {
    let len = (data.len() as u64).to_le_bytes();
    out.write_all(&len)?;
    out.write_all(&masked_crc(&len).to_le_bytes())?;
    out.write_all(data)?;
    out.write_all(&masked_crc(data).to_le_bytes())
}

fn now() -> f64 {
    types::clock::unix_time().as_secs_f64()
}

/// Writes scalars to `<dir>/events.out.tfevents.*` and `<dir>/progress.csv`.
pub struct MetricsLogger {
    events: BufWriter<File>,
    csv: BufWriter<File>,
    pending: BTreeMap<&'static str, f64>,
    dir: PathBuf,
}

impl MetricsLogger {
    /// Creates the directory and both files. An existing `progress.csv` is appended to (resume).
    pub fn create(dir: &Path) -> anyhow::Result<Self> {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("creating log dir {}", dir.display()))?;
        let host = std::env::var("HOSTNAME").unwrap_or_else(|_| "localhost".into());
        let name = format!(
            "events.out.tfevents.{}.{host}.{}",
            now() as u64,
            std::process::id()
        );
        let mut events = BufWriter::new(File::create(dir.join(name))?);
        let header = Event {
            wall_time: now(),
            file_version: Some("brain.Event:2".into()),
            ..Default::default()
        };
        write_record(&mut events, &header.encode_to_vec())?;
        let csv_path = dir.join("progress.csv");
        let fresh = !csv_path.exists();
        let mut csv = BufWriter::new(
            std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(&csv_path)?,
        );
        if fresh {
            writeln!(csv, "step,{}", METRICS.join(","))?;
        }
        Ok(Self {
            events,
            csv,
            pending: BTreeMap::new(),
            dir: dir.to_path_buf(),
        })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Records a value for the next [`dump`](Self::dump). `name` must be one of [`METRICS`].
    pub fn record(&mut self, name: &'static str, value: f64) {
        debug_assert!(METRICS.contains(&name), "unknown metric {name}");
        if value.is_finite() {
            self.pending.insert(name, value);
        }
    }

    /// Writes the recorded values at `step` (one event, one CSV row) and clears them.
    pub fn dump(&mut self, step: u64) -> anyhow::Result<()> {
        if self.pending.is_empty() {
            return Ok(());
        }
        let value = self
            .pending
            .iter()
            .map(|(tag, v)| SummaryValue {
                tag: tag.to_string(),
                simple_value: Some(*v as f32),
            })
            .collect();
        let event = Event {
            wall_time: now(),
            step: step as i64,
            summary: Some(Summary { value }),
            ..Default::default()
        };
        write_record(&mut self.events, &event.encode_to_vec())?;
        let row: Vec<String> = METRICS
            .iter()
            .map(|m| {
                self.pending
                    .get(m)
                    .map(|v| v.to_string())
                    .unwrap_or_default()
            })
            .collect();
        writeln!(self.csv, "{step},{}", row.join(","))?;
        self.events.flush()?;
        self.csv.flush()?;
        self.pending.clear();
        Ok(())
    }
}

/// Reads back the scalars of an event file: (step, tag, value). Used by tests and `plot`.
pub fn read_events(path: &Path) -> anyhow::Result<Vec<(i64, String, f32)>> {
    let bytes = std::fs::read(path)?;
    let mut out = Vec::new();
    let mut at = 0;
    while at + 12 <= bytes.len() {
        let len_bytes = &bytes[at..at + 8];
        let len = u64::from_le_bytes(len_bytes.try_into()?) as usize;
        let len_crc = u32::from_le_bytes(bytes[at + 8..at + 12].try_into()?);
        anyhow::ensure!(
            len_crc == masked_crc(len_bytes),
            "bad length crc at byte {at}"
        );
        let data = bytes
            .get(at + 12..at + 12 + len)
            .context("truncated record")?;
        let crc = u32::from_le_bytes(
            bytes
                .get(at + 12 + len..at + 16 + len)
                .context("truncated crc")?
                .try_into()?,
        );
        anyhow::ensure!(crc == masked_crc(data), "bad data crc at byte {at}");
        let event = Event::decode(data)?;
        for v in event.summary.map(|s| s.value).unwrap_or_default() {
            out.push((event.step, v.tag, v.simple_value.unwrap_or(f32::NAN)));
        }
        at += 16 + len;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_matches_the_standard_check_value() {
        assert_eq!(crc32c::crc32c(b"123456789"), 0xE306_9283);
    }

    #[test]
    fn events_and_csv_round_trip() {
        let dir = std::env::temp_dir().join(format!("metrics-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let mut log = MetricsLogger::create(&dir).unwrap();
        log.record("rollout/ep_rew_mean", -12.5);
        log.record("train/ent_coef", 0.25);
        log.dump(100).unwrap();
        log.record("rollout/ep_rew_mean", 3.0);
        log.dump(200).unwrap();
        drop(log);
        let event_file = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .find(|p| {
                p.file_name()
                    .unwrap()
                    .to_string_lossy()
                    .starts_with("events.out.tfevents")
            })
            .unwrap();
        let scalars = read_events(&event_file).unwrap();
        assert_eq!(
            scalars,
            vec![
                (100, "rollout/ep_rew_mean".to_string(), -12.5),
                (100, "train/ent_coef".to_string(), 0.25),
                (200, "rollout/ep_rew_mean".to_string(), 3.0),
            ]
        );
        let csv = std::fs::read_to_string(dir.join("progress.csv")).unwrap();
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(lines.len(), 3);
        assert!(lines[0].starts_with("step,rollout/ep_rew_mean,"));
        assert!(lines[1].starts_with("100,-12.5,"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
