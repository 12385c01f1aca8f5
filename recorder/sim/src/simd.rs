//! Run-time dispatch to code compiled for wider x86-64 instruction sets, one check per feature
//! set.
//!
//! A function compiled with `#[target_feature(enable = "...")]` may only be called on a
//! processor that has every feature the attribute lists: anything less is undefined behaviour
//! (the compiler may use any instruction of the set anywhere in the function). So each check
//! here tests exactly one list, word for word, and a dispatch site calls the check whose list is
//! its function's:
//!
//! | check | `#[target_feature(enable = ...)]` | used by |
//! | --- | --- | --- |
//! | [`avx2`] | `"avx2"` | the background, the object's shading, the colour noise |
//! | [`avx2_bmi`] | `"avx2,bmi1,bmi2,lzcnt"` | the JPEG encoder (bit scans and shifts) |
//!
//! The unit test `every_target_feature_function_is_called_behind_its_check` reads this crate's
//! sources and fails when a function enables a list that has no check here, or when one is
//! called without its check in front of the call. The standard library caches what it detects,
//! so a check is one relaxed atomic load after the first.
//!
//! In this crate's unit tests, [`baseline`] runs a closure with every check false on its
//! thread: the accelerated paths and their baseline twins then run on the same input.

/// The feature list of [`avx2`], as its functions' `#[target_feature]` attribute spells it.
pub const AVX2: &str = "avx2";
/// The feature list of [`avx2_bmi`], as its functions' `#[target_feature]` attribute spells it.
pub const AVX2_BMI: &str = "avx2,bmi1,bmi2,lzcnt";

/// Whether this processor runs functions compiled with
/// `#[target_feature(enable = "avx2")]` ([`AVX2`]).
#[inline]
pub fn avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        !forced_baseline() && std::is_x86_feature_detected!("avx2")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Whether this processor runs functions compiled with
/// `#[target_feature(enable = "avx2,bmi1,bmi2,lzcnt")]` ([`AVX2_BMI`]): every one of the four,
/// since a processor can have AVX2 and BMI2 without LZCNT.
#[inline]
pub fn avx2_bmi() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        !forced_baseline()
            && std::is_x86_feature_detected!("avx2")
            && std::is_x86_feature_detected!("bmi1")
            && std::is_x86_feature_detected!("bmi2")
            && std::is_x86_feature_detected!("lzcnt")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

#[cfg(test)]
thread_local! {
    static BASELINE: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Whether [`baseline`] turned the checks off on this thread (only ever in unit tests).
#[inline(always)]
fn forced_baseline() -> bool {
    #[cfg(test)]
    {
        BASELINE.with(std::cell::Cell::get)
    }
    #[cfg(not(test))]
    {
        false
    }
}

/// Runs `f` with every check of this module false on this thread, so every dispatch site takes
/// its baseline path: for comparing an accelerated path with its twin on the same input.
#[cfg(test)]
pub(crate) fn baseline<T>(f: impl FnOnce() -> T) -> T {
    struct Restore(bool);
    impl Drop for Restore {
        fn drop(&mut self) {
            BASELINE.with(|b| b.set(self.0));
        }
    }
    let _restore = Restore(BASELINE.with(|b| b.replace(true)));
    f()
}

/// Whether the accelerated path `what` that `check` guards can run here, for a test that
/// compares it with its baseline twin. When it cannot, the test must not pass as if it had
/// compared anything: under `CI=true` this panics (the CI machine is to have the features);
/// elsewhere it writes `skipped: no <what>` to the terminal (past the test harness's output
/// capture, so it shows on a passing run) and returns false.
#[cfg(test)]
pub(crate) fn present_or_skip(check: fn() -> bool, what: &str, test: &str) -> bool {
    if check() {
        return true;
    }
    assert!(
        std::env::var("CI").as_deref() != Ok("true"),
        "{test}: this processor has no {what}, and CI=true requires the comparison"
    );
    use std::io::Write;
    let _ = writeln!(
        std::io::stderr(),
        "{test}: skipped: no {what} on this processor"
    );
    false
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The check of a `#[target_feature]` list, by its name in the sources.
    fn check_of(list: &str) -> Option<&'static str> {
        match list {
            AVX2 => Some("simd::avx2()"),
            AVX2_BMI => Some("simd::avx2_bmi()"),
            _ => None,
        }
    }

    #[test]
    fn every_target_feature_function_is_called_behind_its_check() {
        let src = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
        let mut functions = 0;
        for entry in std::fs::read_dir(&src).expect("the crate's sources") {
            let path = entry.expect("an entry").path();
            if path.extension().is_none_or(|e| e != "rs") || path.ends_with("simd.rs") {
                continue;
            }
            let text = std::fs::read_to_string(&path).expect("a source file");
            let lines: Vec<&str> = text.lines().collect();
            let name = path.display();
            for (i, line) in lines.iter().enumerate() {
                let Some(rest) = line.trim().strip_prefix("#[target_feature(enable = \"") else {
                    continue;
                };
                let list = rest.split('"').next().unwrap_or_default();
                let check = check_of(list).unwrap_or_else(|| {
                    panic!(
                        "{name}:{}: no check in simd.rs tests exactly {list:?}",
                        i + 1
                    )
                });
                // The function the attribute is on, then every call of it.
                let f = lines[i + 1..]
                    .iter()
                    .find_map(|l| {
                        let l = l.trim_start().trim_start_matches("pub ").trim_start();
                        l.strip_prefix("fn ")
                            .and_then(|r| r.split(['(', '<']).next())
                            .map(str::to_owned)
                    })
                    .unwrap_or_else(|| panic!("{name}:{}: no function after it", i + 1));
                functions += 1;
                let calls: Vec<usize> = lines
                    .iter()
                    .enumerate()
                    .filter(|(_, l)| {
                        l.contains(&format!("{f}(")) && !l.contains(&format!("fn {f}("))
                    })
                    .map(|(j, _)| j)
                    .collect();
                assert!(!calls.is_empty(), "{name}: {f} is never called");
                for j in calls {
                    let guarded = lines[j.saturating_sub(6)..j]
                        .iter()
                        .any(|l| l.contains("if ") && l.contains(check));
                    assert!(
                        guarded,
                        "{name}:{}: {f} (compiled for {list:?}) is called without `if {check}` \
                         just before",
                        j + 1
                    );
                }
            }
        }
        assert!(functions >= 4, "{functions} accelerated functions found");
    }

    #[test]
    fn baseline_turns_every_check_off_on_its_thread_only() {
        let (a, b) = (avx2(), avx2_bmi());
        assert!(!a || !b || avx2_bmi() == b, "stable");
        assert!(baseline(|| !avx2() && !avx2_bmi()));
        assert_eq!((avx2(), avx2_bmi()), (a, b), "restored");
        // A processor with the four has the one.
        assert!(!avx2_bmi() || avx2());
    }
}
