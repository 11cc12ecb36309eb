//! The tree keeps its layering (issue 30): the stage layer imports nothing from
//! control, no file is over 600 lines outside its tests, and no result of sending the
//! stage to 0 V (or disarming a board) is thrown away.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).expect("readable source tree") {
        let path = entry.expect("a directory entry").path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

fn sources(under: &str) -> Vec<(PathBuf, String)> {
    let mut files = Vec::new();
    rust_files(Path::new(under), &mut files);
    files.sort();
    files
        .into_iter()
        .map(|p| {
            let text = std::fs::read_to_string(&p).expect("a readable source file");
            (p, text)
        })
        .collect()
}

/// The lines of `text` outside its `#[cfg(test)] mod … { … }` blocks.
fn lines_outside_tests(text: &str) -> usize {
    let lines: Vec<&str> = text.lines().collect();
    let (mut count, mut i) = (0, 0);
    while i < lines.len() {
        let opens_tests = lines[i].trim() == "#[cfg(test)]"
            && lines
                .get(i + 1)
                .is_some_and(|l| l.trim_start().starts_with("mod ") && l.trim_end().ends_with('{'));
        if opens_tests {
            let mut depth = 0i64;
            let mut j = i + 1;
            while j < lines.len() {
                depth +=
                    lines[j].matches('{').count() as i64 - lines[j].matches('}').count() as i64;
                if depth == 0 {
                    break;
                }
                j += 1;
            }
            i = j + 1;
            continue;
        }
        count += 1;
        i += 1;
    }
    count
}

#[test]
fn the_stage_layer_imports_nothing_from_control() {
    let offenders: Vec<String> = sources("src/stage")
        .iter()
        .flat_map(|(p, text)| {
            text.lines()
                .enumerate()
                .filter(|(_, l)| {
                    l.contains("crate::control") || l.contains("piezo_workbench::control")
                })
                .map(move |(k, l)| format!("{}:{}: {}", p.display(), k + 1, l.trim()))
        })
        .collect();
    assert!(offenders.is_empty(), "{offenders:#?}");
}

#[test]
fn no_file_is_over_600_lines_outside_its_tests() {
    let long: Vec<String> = sources("src")
        .iter()
        .map(|(p, text)| (p, lines_outside_tests(text)))
        .filter(|(_, n)| *n > 600)
        .map(|(p, n)| format!("{}: {n}", p.display()))
        .collect();
    assert!(long.is_empty(), "{long:#?}");
}

#[test]
fn no_result_of_going_safe_or_disarming_is_thrown_away() {
    let dropped: Vec<String> = sources("src")
        .iter()
        .flat_map(|(p, text)| {
            text.lines()
                .enumerate()
                .filter(|(_, l)| {
                    l.contains("let _ =") && (l.contains("go_safe") || l.contains("disarm"))
                })
                .map(move |(k, l)| format!("{}:{}: {}", p.display(), k + 1, l.trim()))
        })
        .collect();
    assert!(dropped.is_empty(), "{dropped:#?}");
}

#[test]
fn the_counter_skips_test_modules_and_only_them() {
    let text = "fn a() {}\n#[cfg(test)]\nmod tests {\n    fn b() {\n    }\n}\nfn c() {}\n";
    assert_eq!(lines_outside_tests(text), 2);
}
