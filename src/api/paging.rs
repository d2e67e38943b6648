//! The page helpers of the List calls: the page size a request asks for, and cutting a fetched
//! page with the next page's token.

use super::error::{ApiError, ApiResult};

/// 0 means the default; otherwise 1..=1000.
pub fn page_size(field: &str, v: i32) -> ApiResult<u32> {
    match v {
        0 => Ok(100),
        1..=1000 => Ok(v as u32),
        _ => Err(ApiError::field(
            field,
            "PAGE_SIZE_INVALID",
            format!("{v} is not within 1-1000"),
        )),
    }
}

/// Cuts a list fetched with `limit + 1` rows to `limit`, with the next page's token when the
/// extra row showed that more follow.
pub fn split_page<T>(mut rows: Vec<T>, limit: u32, token_after: impl Fn(&T) -> String) -> (Vec<T>, String) {
    let more = rows.len() > limit as usize;
    rows.truncate(limit as usize);
    let next = match (more, rows.last()) {
        (true, Some(last)) => token_after(last),
        _ => String::new(),
    };
    (rows, next)
}
