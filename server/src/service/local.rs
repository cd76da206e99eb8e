//! A server running on a task of the current runtime: tests on port 0, the benchmarks and
//! programs that embed the planner.

use std::net::SocketAddr;

use tokio::net::TcpListener;
use tokio::sync::oneshot;

use super::{Server, ServerError, ServerHandle};

/// A server running on a task of the current runtime (tests, benchmarks, embedding programs).
pub struct LocalServer {
    /// Where it listens.
    pub addr: SocketAddr,
    /// Reloads it.
    pub handle: ServerHandle,
    tls: bool,
    stop: oneshot::Sender<()>,
    task: tokio::task::JoinHandle<Result<(), ServerError>>,
}

impl LocalServer {
    /// `http://ADDR`, or `https://localhost:PORT` when it serves TLS (certificates name
    /// hosts, not loopback addresses), for clients.
    pub fn url(&self) -> String {
        if self.tls {
            format!("https://localhost:{}", self.addr.port())
        } else {
            format!("http://{}", self.addr)
        }
    }

    /// Shuts it down gracefully (admitted requests finish) and waits until it has stopped.
    ///
    /// # Errors
    /// What [`Server::run`] returned.
    pub async fn stop(self) -> Result<(), ServerError> {
        let _ = self.stop.send(());
        self.task.await.map_err(|e| ServerError::Config(format!("server task failed: {e}")))?
    }
}

impl Server {
    /// Binds `addr` (port 0 picks a free port) and runs the server on a task until
    /// [`LocalServer::stop`].
    ///
    /// # Errors
    /// The bind error.
    pub async fn spawn(self, addr: SocketAddr) -> Result<LocalServer, ServerError> {
        let listener = TcpListener::bind(addr).await?;
        let addr = listener.local_addr()?;
        let handle = self.handle();
        let tls = self.tls.is_some();
        let (stop, stopped) = oneshot::channel::<()>();
        let task = tokio::spawn(self.run(listener, None, async {
            let _ = stopped.await;
        }));
        Ok(LocalServer { addr, handle, tls, stop, task })
    }
}
