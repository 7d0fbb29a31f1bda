//! The text layer's tests: numbers parse as std parses them, the parallel parse keeps file
//! order and line numbers, the earliest error wins, and short input is reported.

use super::*;

#[test]
fn numbers_parse_as_std_parses_them() {
    let cases = [
        "1",
        "-2.5e3",
        "1.",
        ".5",
        "+1",
        "-0",
        "0.1",
        "123.23215387115178",
        "4.9e-324",
        "2.5e-324",
        "1e-400",
        "1e400",
        "1.7976931348623157e308",
        "inf",
        "-Infinity",
        "NaN",
        "nan",
        "1e",
        "e5",
        ".",
        "",
        "+",
        "-",
        "0x10",
        "1_0",
        " 1",
        "1 ",
        "1,5",
        "infinit",
        "nan(1)",
        "1.5E+3",
        "--1",
        "1e+-3",
        "١",
        "00000000000000000000000000000000001.25",
    ];
    for c in cases {
        let std: Option<f64> = c.parse().ok();
        assert_eq!(
            parse_f64(c.as_bytes()).map(f64::to_bits),
            std.map(f64::to_bits),
            "{c:?}"
        );
    }
    assert_eq!(parse_f64(b"\xff1"), None);
}

#[test]
fn parallel_lines_keep_file_order_and_line_numbers() {
    // Enough lines for many chunks.
    let mut text = String::from("# header\n");
    for i in 0..200_000 {
        text.push_str(&format!("{i}\r\n"));
        if i % 1000 == 0 {
            text.push_str("\n# comment\n");
        }
    }
    let mut out = Vec::new();
    let n = parse_lines_into(
        &Source::in_memory(text.as_bytes()),
        text.as_bytes(),
        1,
        &mut out,
        |l| !l.is_empty() && !l.starts_with(b"#"),
        |l, at, _: &mut ()| {
            let v = parse_f64(l).unwrap();
            Ok(Particle {
                center: [v, 0.0, 0.0],
                radius: 1.0,
                color: [0.0; 3],
                opacity: match at {
                    Location::Line(n) => n as f64,
                    Location::Byte(_) => -1.0,
                },
            })
        },
    )
    .unwrap();
    assert_eq!(n, 200_000);
    for (i, p) in out.iter().enumerate() {
        assert_eq!(p.center[0], i as f64);
        // Line of value i: the header, i values, two lines after each multiple of 1000 before it.
        let i = i as u64;
        assert_eq!(p.opacity, (2 + i + 2 * i.div_ceil(1000)) as f64);
    }
}

#[test]
fn earliest_error_wins() {
    let mut text = String::new();
    for i in 0..100_000 {
        text.push_str(if i == 70_000 || i == 90_000 { "bad\n" } else { "1\n" });
    }
    let mut out = Vec::new();
    let e = parse_lines_into(
        &Source::in_memory(text.as_bytes()),
        text.as_bytes(),
        1,
        &mut out,
        |_| true,
        |l, at, _: &mut ()| {
            parse_f64(l)
                .ok_or_else(|| FormatError::syntax(std::path::Path::new("f"), at, "bad"))
                .map(|v| Particle {
                    center: [v; 3],
                    radius: 1.0,
                    color: [0.0; 3],
                    opacity: 1.0,
                })
        },
    )
    .unwrap_err();
    assert!(e.to_string().contains("line 70001"), "{e}");
    // Windows before the failing one reached the sink; the failing one did not
    // (`load_set_into` rolls back the rest).
    assert!(out.len() < 70_000, "{} particles committed", out.len());
}

#[test]
fn lines_skip_counts_and_reports_short_input() {
    let mut l = Lines::new(b"a\r\nb\nc");
    assert_eq!(l.next_line(), Some((&b"a"[..], 1)));
    assert_eq!(l.skip(2), Some(3..6));
    assert_eq!(l.next_line(), None);
    let mut l = Lines::new(b"a\nb\n");
    assert_eq!(l.skip(3), None);
}
