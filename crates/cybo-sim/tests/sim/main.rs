//! Integration tests of cybo-sim (one binary; modules by topic).

mod basics;
mod oracle;
