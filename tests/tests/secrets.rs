//! Secrets stay out of `--help`: every binary that takes `--token` from `UBRL_TOKEN` names the
//! variable but never prints its value.

use std::process::Command;
use ubrl_tests::bin;

#[test]
fn help_names_the_token_variable_but_never_prints_its_value() {
    let secret = "s3cr3t-do-not-print";
    for (name, args) in [
        ("replay", &["serve", "--help"][..]),
        ("replay", &["stats", "--help"][..]),
        ("learner", &["serve", "--help"][..]),
        ("actor", &["--help"][..]),
    ] {
        let out = Command::new(bin(name))
            .args(args)
            .env("UBRL_TOKEN", secret)
            .output()
            .unwrap();
        let text = format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(out.status.success(), "{name} {args:?}: {text}");
        assert!(
            text.contains("UBRL_TOKEN"),
            "{name} {args:?} should name the variable: {text}"
        );
        assert!(!text.contains(secret), "{name} {args:?} printed the token: {text}");
    }
}
