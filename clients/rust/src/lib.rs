//! `hint-client`: the thin client robots link. It connects to a `hint-server`, sends plan
//! requests with a deadline, retries the ones that failed with UNAVAILABLE (server restarting,
//! connection dropped) with exponential backoff, and opens a plan stream for high-rate control.
//! It depends on the generated wire types only: no burn, no wgpu.

use std::time::Duration;

use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::{Channel, Endpoint};
use tonic::{Code, Request, Status, Streaming};

use hint_proto::PlannerClient;
pub use hint_proto::v1 as pb;

/// What went wrong talking to the server.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// The address is not a valid URL.
    #[error("bad server address '{0}': {1}")]
    Address(String, String),
    /// Could not connect.
    #[error("cannot connect to {0}: {1}")]
    Connect(String, tonic::transport::Error),
    /// The server answered with an error status.
    #[error("{}: {}", .0.code(), .0.message())]
    Status(#[from] Status),
}

/// Retry and deadline settings.
#[derive(Clone, Debug)]
pub struct ClientConfig {
    /// Deadline of each attempt (sent as `grpc-timeout`).
    pub timeout: Duration,
    /// Attempts in all for a request that fails with UNAVAILABLE.
    pub attempts: u32,
    /// Wait before the first retry; doubled each time.
    pub backoff: Duration,
}

impl Default for ClientConfig {
    fn default() -> Self {
        Self { timeout: Duration::from_secs(1), attempts: 4, backoff: Duration::from_millis(50) }
    }
}

/// A connection to a `hint-server`.
#[derive(Clone, Debug)]
pub struct Client {
    inner: PlannerClient<Channel>,
    config: ClientConfig,
}

impl Client {
    /// Connects to `url` (e.g. `http://127.0.0.1:50051`).
    ///
    /// # Errors
    /// [`ClientError::Address`] or [`ClientError::Connect`].
    pub async fn connect(url: &str, config: ClientConfig) -> Result<Self, ClientError> {
        let endpoint = Endpoint::from_shared(url.to_string())
            .map_err(|e| ClientError::Address(url.into(), e.to_string()))?;
        let channel = endpoint
            .connect_timeout(Duration::from_secs(5))
            .connect()
            .await
            .map_err(|e| ClientError::Connect(url.into(), e))?;
        Ok(Self { inner: PlannerClient::new(channel).max_decoding_message_size(16 << 20), config })
    }

    /// The settings.
    pub fn config(&self) -> &ClientConfig {
        &self.config
    }

    /// One plan, with the configured deadline, retried on UNAVAILABLE.
    ///
    /// # Errors
    /// [`ClientError::Status`] with the server's status (after the last attempt for UNAVAILABLE).
    pub async fn plan(
        &mut self,
        request: pb::PlanRequest,
    ) -> Result<pb::PlanResponse, ClientError> {
        let mut wait = self.config.backoff;
        let mut attempt = 1;
        loop {
            let mut req = Request::new(request.clone());
            req.set_timeout(self.config.timeout);
            match self.inner.plan(req).await {
                Ok(r) => return Ok(r.into_inner()),
                Err(s) if s.code() == Code::Unavailable && attempt < self.config.attempts => {
                    tokio::time::sleep(wait).await;
                    wait *= 2;
                    attempt += 1;
                }
                Err(s) => return Err(s.into()),
            }
        }
    }

    /// Which robots and perception model the server serves, and its limits.
    ///
    /// # Errors
    /// The server's status.
    pub async fn list_robots(&mut self) -> Result<pb::ListRobotsResponse, ClientError> {
        let mut req = Request::new(pb::ListRobotsRequest {});
        req.set_timeout(self.config.timeout);
        Ok(self.inner.list_robots(req).await?.into_inner())
    }

    /// Asks the server to reload its model repository.
    ///
    /// # Errors
    /// FAILED_PRECONDITION with the reason when the new repository is broken.
    pub async fn reload(&mut self) -> Result<pb::ReloadResponse, ClientError> {
        Ok(self.inner.reload(pb::ReloadRequest {}).await?.into_inner())
    }

    /// Opens a plan stream: send requests on the returned sender, read one response per request,
    /// in order, from the returned stream.
    ///
    /// # Errors
    /// The server's status when the stream cannot be opened.
    pub async fn stream(
        &mut self,
    ) -> Result<(mpsc::Sender<pb::PlanRequest>, Streaming<pb::PlanResponse>), ClientError> {
        let (tx, rx) = mpsc::channel(4);
        let responses = self.inner.plan_stream(ReceiverStream::new(rx)).await?.into_inner();
        Ok((tx, responses))
    }
}

/// An image message for `data` (`[54][96][3]` bytes).
pub fn image(data: Vec<u8>) -> pb::Image {
    pb::Image { height: 54, width: 96, channels: 3, data }
}
