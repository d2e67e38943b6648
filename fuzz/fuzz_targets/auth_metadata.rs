//! Arbitrary `authorization` and `grpc-timeout` values -> the parsers of the authentication
//! layer: never panic; a parsed key re-reveals to a token that parses to the same key; a parsed
//! timeout is at most the largest the gRPC spec allows (8 digits of hours).
#![no_main]

use std::time::Duration;

use handmodel::api::auth::parse_grpc_timeout;
use handmodel::domain::ApiKeyToken;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|input: (&str, &str)| {
    let (authorization, timeout) = input;
    let token = authorization.strip_prefix("Bearer ").unwrap_or(authorization);
    if let Some(key) = ApiKeyToken::parse(token) {
        let again = ApiKeyToken::parse(&key.reveal()).expect("a revealed key parses");
        assert_eq!(again.id, key.id);
        assert!(again.matches(&key.digest()));
    }
    if let Some(d) = parse_grpc_timeout(timeout) {
        assert!(d <= Duration::from_secs(99_999_999 * 3600));
    }
});
