//! `exo-lab soak`: the multi-process test families run again and again beside busy
//! loops, with pass rates per test. Pure parts here: the filter of the multi-process
//! tests (read from `.config/nextest.toml`, so it cannot drift from the group CI runs
//! them in), nextest's result lines, and the tally.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// The filter of the `processes` test group in a nextest configuration's text: every
/// override whose `test-group` is `processes`, joined with `|`.
pub fn processes_filter(nextest_toml: &str) -> Result<String, String> {
    let value: toml::Value = toml::from_str(nextest_toml).map_err(|e| e.to_string())?;
    let overrides = value
        .get("profile")
        .and_then(|p| p.get("default"))
        .and_then(|d| d.get("overrides"))
        .and_then(toml::Value::as_array)
        .ok_or("no [[profile.default.overrides]]")?;
    let filters: Vec<String> = overrides
        .iter()
        .filter(|o| o.get("test-group").and_then(toml::Value::as_str) == Some("processes"))
        .filter_map(|o| o.get("filter").and_then(toml::Value::as_str))
        .map(|f| format!("({f})"))
        .collect();
    if filters.is_empty() {
        return Err(String::from(
            "no override puts a test in the processes group",
        ));
    }
    Ok(filters.join(" | "))
}

/// One test's result in a nextest run's output: `PASS [ 1.2s] (3/9) crate::binary name`.
pub fn result_line(line: &str) -> Option<(bool, String)> {
    let line = line.trim_start();
    let (passed, rest) = if let Some(rest) = line.strip_prefix("PASS ") {
        (true, rest)
    } else if let Some(rest) = line.strip_prefix("FAIL ") {
        (false, rest)
    } else if let Some(rest) = line.strip_prefix("TIMEOUT ") {
        (false, rest)
    } else if let Some(rest) = line
        .strip_prefix("SIGSEGV ")
        .or(line.strip_prefix("SIGABRT "))
    {
        (false, rest)
    } else {
        return None;
    };
    // `[ time] (i/n) name`: the name follows the counter.
    let after = rest.split_once(") ").map(|(_, name)| name)?;
    Some((passed, after.trim().to_owned()))
}

/// Pass counts per test over the runs.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SoakTally {
    pub runs: u32,
    pub load: u32,
    /// By test: (passed, failed).
    pub tests: BTreeMap<String, (u32, u32)>,
    /// By test: the runs (1-based) it failed in, whose logs the soak kept.
    #[serde(default)]
    pub failed_in: BTreeMap<String, Vec<u32>>,
    /// The host's steal of the machine's CPUs during each run, s (all CPUs together;
    /// empty for runs booked before it was recorded): a failing run beside a large steal
    /// points at the host (docs/findings.md).
    #[serde(default)]
    pub steal_s: Vec<f64>,
}

impl SoakTally {
    /// Books one run's output and returns the tests that failed in it; a test fails a
    /// run if any of its result lines in it is a failure (nextest prints a failure again
    /// in its final summary).
    pub fn book(&mut self, output: &str) -> Vec<String> {
        let mut seen: BTreeMap<String, bool> = BTreeMap::new();
        for (passed, name) in output.lines().filter_map(result_line) {
            let entry = seen.entry(name).or_insert(passed);
            *entry = *entry && passed;
        }
        self.runs += 1;
        let mut failed = Vec::new();
        for (name, passed) in seen {
            let counts = self.tests.entry(name.clone()).or_insert((0, 0));
            if passed {
                counts.0 += 1;
            } else {
                counts.1 += 1;
                self.failed_in
                    .entry(name.clone())
                    .or_default()
                    .push(self.runs);
                failed.push(name);
            }
        }
        failed
    }

    /// The table: each test with its passes out of its runs, failures first.
    pub fn table(&self) -> String {
        let mut rows: Vec<(&String, &(u32, u32))> = self.tests.iter().collect();
        rows.sort_by_key(|(name, (_, failed))| (std::cmp::Reverse(*failed), (*name).clone()));
        let mut text = format!(
            "soak: {} run(s) at load {} ({} tests)\n",
            self.runs,
            self.load,
            rows.len()
        );
        for (name, (passed, failed)) in rows {
            text.push_str(&format!("{passed:>4}/{:<4} {name}", passed + failed));
            if let Some(runs) = self.failed_in.get(name) {
                let runs: Vec<String> = runs.iter().map(u32::to_string).collect();
                text.push_str(&format!("  (failed in run {})", runs.join(", ")));
            }
            text.push('\n');
        }
        if !self.steal_s.is_empty() {
            let runs: Vec<String> = self.steal_s.iter().map(|s| format!("{s:.2}")).collect();
            text.push_str(&format!(
                "the host's steal in each run recorded, s: {}\n",
                runs.join(" ")
            ));
        }
        text
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn the_filter_is_the_processes_groups_own() {
        let text = std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../.config/nextest.toml"
        ))
        .unwrap();
        let filter = processes_filter(&text).unwrap();
        assert!(
            filter.contains("binary(supervised)") && filter.contains("binary(netns_faults)"),
            "{filter}"
        );
        assert!(processes_filter("[test-groups]\n").is_err());
    }

    #[test]
    fn results_are_read_from_nextest_lines_and_tallied() {
        let run1 = "        PASS [   3.7s] (1/3) rehabexos-tests::supervised killing\n\
                    \u{20}       FAIL [   6.8s] (2/3) rehabexos-tests::faults kill\n\
                    \u{20}    Summary [ 10s] 3 tests run: 2 passed, 1 failed\n\
                    \u{20}       FAIL [   6.8s] (2/3) rehabexos-tests::faults kill\n\
                    \u{20}    TIMEOUT [ 60.0s] (3/3) rehabexos-tests::netns arm\n";
        let run2 = "        PASS [   3.7s] (1/3) rehabexos-tests::supervised killing\n\
                    \u{20}       PASS [   6.8s] (2/3) rehabexos-tests::faults kill\n\
                    \u{20}       PASS [   6.8s] (3/3) rehabexos-tests::netns arm\n";
        let mut tally = SoakTally {
            load: 2,
            ..SoakTally::default()
        };
        assert_eq!(
            tally.book(run1),
            ["rehabexos-tests::faults kill", "rehabexos-tests::netns arm"]
        );
        assert!(tally.book(run2).is_empty());
        assert_eq!(tally.failed_in["rehabexos-tests::faults kill"], [1]);
        assert_eq!(tally.runs, 2);
        assert_eq!(tally.tests["rehabexos-tests::supervised killing"], (2, 0));
        assert_eq!(tally.tests["rehabexos-tests::faults kill"], (1, 1));
        assert_eq!(tally.tests["rehabexos-tests::netns arm"], (1, 1));
        tally.steal_s = vec![0.5, 0.04];
        let table = tally.table();
        assert!(
            table.ends_with("the host's steal in each run recorded, s: 0.50 0.04\n"),
            "{table}"
        );
        assert!(
            table.starts_with("soak: 2 run(s) at load 2 (3 tests)\n   1/2"),
            "{table}"
        );
        assert!(
            table.contains("1/2    rehabexos-tests::faults kill  (failed in run 1)\n"),
            "{table}"
        );
        // A tally read back from its JSON goes on counting (a soak resumed).
        let json = serde_json::to_string(&tally).unwrap();
        let mut resumed: SoakTally = serde_json::from_str(&json).unwrap();
        assert_eq!(resumed, tally);
        resumed.book(run1);
        assert_eq!(resumed.failed_in["rehabexos-tests::faults kill"], [1, 3]);
        assert!(result_line("   Compiling x").is_none());
    }
}
