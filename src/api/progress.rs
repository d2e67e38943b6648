//! `SessionService.GetProgress` and `RenderProgressChart`: series of stored session metrics.

use super::AppState;
use super::error::{ApiError, ApiResult};
use crate::domain::ClinicId;
use crate::proto;

pub async fn progress(
    _state: &AppState,
    _clinic: ClinicId,
    _r: &proto::GetProgressRequest,
) -> ApiResult<proto::Progress> {
    Err(ApiError::field("metrics", "NOT_YET", "progress is being written"))
}

pub async fn chart(
    _state: &AppState,
    _clinic: ClinicId,
    _r: &proto::RenderProgressChartRequest,
) -> ApiResult<proto::ProgressChart> {
    Err(ApiError::field("query", "NOT_YET", "charts are being written"))
}
