//! Bad input: clear errors that name the file and the problem, never a panic.

#[test]
fn placeholder_until_written() {}
