//! The stop request: SIGTERM or Ctrl-C, listened for from before the server listens.
//!
//! tokio keeps the process's handler from the moment a signal stream is installed, so a
//! supervisor that stops the server the moment it listens gets a drain, not the default kill.
//! A second signal while draining exits at once.

/// SIGTERM and Ctrl-C, listened for from the moment [`StopSignal::install`] runs.
pub struct StopSignal {
    #[cfg(unix)]
    term: Option<tokio::signal::unix::Signal>,
}

impl StopSignal {
    /// Starts listening (needs a tokio runtime).
    pub fn install() -> Self {
        Self {
            #[cfg(unix)]
            term: tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).ok(),
        }
    }

    /// Completes on the first Ctrl-C or SIGTERM; from then on a second one exits the process
    /// with status 130.
    pub async fn stop_requested(mut self) {
        self.next().await;
        tokio::spawn(async move {
            self.next().await;
            eprintln!("reward-server: second stop signal; exiting at once");
            std::process::exit(130);
        });
    }

    /// Completes on the next Ctrl-C or SIGTERM.
    async fn next(&mut self) {
        let ctrl_c = async {
            let _ = tokio::signal::ctrl_c().await;
        };
        #[cfg(unix)]
        let term = async {
            match self.term.as_mut() {
                Some(term) => {
                    term.recv().await;
                }
                None => std::future::pending().await,
            }
        };
        #[cfg(not(unix))]
        let term = std::future::pending::<()>();
        tokio::select! {
            _ = ctrl_c => {},
            _ = term => {},
        }
    }
}
