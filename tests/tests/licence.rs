//! One licence everywhere: the workspace's SPDX expression is the Python package's, and each
//! licence it names ships as a file at the top of the repository; the citation file names
//! the same expression.

use lcrl_tests::workspace_root;

/// The quoted value of the first line of `text` that starts with `key` (`key = "value"`,
/// `key: "value"` or `key = { text = "value" }`).
fn quoted_value(text: &str, key: &str) -> Option<String> {
    let line = text.lines().find(|l| l.trim_start().starts_with(key))?;
    let start = line.find('"')? + 1;
    let end = start + line[start..].find('"')?;
    Some(line[start..end].to_string())
}

#[test]
fn every_manifest_names_one_licence_and_each_ships_as_a_file() {
    let root = workspace_root();
    let read = |p: &str| std::fs::read_to_string(root.join(p)).expect(p);
    let workspace = quoted_value(&read("Cargo.toml"), "license =").expect("workspace licence");
    let python = quoted_value(&read("deploy/python/lcrl_gym/pyproject.toml"), "license =")
        .expect("pyproject licence");
    let citation = quoted_value(&read("CITATION.cff"), "license:").expect("citation licence");
    assert_eq!(python, workspace);
    assert_eq!(citation, workspace);
    let ids: Vec<&str> = workspace.split(" OR ").collect();
    assert!(
        !ids.is_empty() && ids.iter().all(|id| !id.is_empty()),
        "{workspace}"
    );
    for id in ids {
        let file = match id {
            "MIT" => "LICENSE-MIT",
            "Apache-2.0" => "LICENSE-APACHE",
            other => panic!("no licence file is known for {other}"),
        };
        let text = read(file);
        let title = if id == "MIT" {
            "MIT License"
        } else {
            "Apache License"
        };
        assert!(text.contains(title), "{file} is not the {id} text");
    }
    // Each crate takes the workspace's licence rather than naming its own.
    let manifest = read("Cargo.toml");
    let members = manifest
        .lines()
        .find(|l| l.starts_with("members"))
        .expect("members");
    for member in members.split('"').skip(1).step_by(2) {
        let crate_manifest = read(&format!("{member}/Cargo.toml"));
        assert!(
            crate_manifest.contains("license.workspace = true"),
            "{member}/Cargo.toml does not take the workspace's licence"
        );
    }
}
