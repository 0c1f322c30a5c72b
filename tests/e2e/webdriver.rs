//! Headless Chromium driven over WebDriver: a `chromedriver` of the test's own on a free
//! port (Debian `chromium-driver`), and one browser session of it.

use std::os::unix::process::CommandExt;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use fantoccini::wd::WebDriverCompatibleCommand;
use fantoccini::{Client, ClientBuilder, Locator};
use serde_json::{Value, json};

pub struct Browser {
    pub client: Client,
    driver: Child,
}

impl Browser {
    /// Starts `chromedriver` and a headless Chromium session of it whose console is logged.
    pub async fn start() -> Browser {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let driver_path = std::env::var("CHROMEDRIVER").unwrap_or_else(|_| "chromedriver".into());
        let driver = Command::new(&driver_path)
            .arg(format!("--port={port}"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .process_group(0)
            .spawn()
            .unwrap_or_else(|e| {
                panic!("cannot start {driver_path} ({e}): run scripts/setup.sh (Debian chromium-driver)")
            });
        let mut browser_options = json!({
            "args": [
                "--headless=new",
                "--no-sandbox",
                "--use-angle=swiftshader",
                "--enable-unsafe-swiftshader",
                "--window-size=1400,1000",
            ]
        });
        if let Ok(binary) = std::env::var("CHROMIUM") {
            browser_options["binary"] = binary.into();
        }
        let mut capabilities = serde_json::Map::new();
        capabilities.insert("browserName".into(), "chrome".into());
        capabilities.insert("goog:chromeOptions".into(), browser_options);
        capabilities.insert("goog:loggingPrefs".into(), json!({ "browser": "ALL" }));
        let url = format!("http://127.0.0.1:{port}");
        let deadline = Instant::now() + Duration::from_secs(30);
        let browser = Browser {
            client: loop {
                let connector = hyper_util::client::legacy::connect::HttpConnector::new();
                match ClientBuilder::new(connector)
                    .capabilities(capabilities.clone())
                    .connect(&url)
                    .await
                {
                    Ok(client) => break client,
                    Err(_) if Instant::now() < deadline => {
                        tokio::time::sleep(Duration::from_millis(100)).await;
                    }
                    Err(err) => panic!(
                        "no Chromium session from {driver_path} ({err}): run scripts/setup.sh (Debian chromium and chromium-driver)"
                    ),
                }
            },
            driver,
        };
        browser
            .client
            .set_window_size(1400, 1000)
            .await
            .expect("window size");
        browser
    }

    /// What the browser logged at error level since the last call: console errors, uncaught
    /// exceptions and failed loads (a 4xx or 5xx answer among them).
    pub async fn errors(&self) -> Vec<String> {
        let entries = self
            .client
            .issue_cmd(BrowserLog)
            .await
            .expect("the browser's log");
        entries
            .as_array()
            .into_iter()
            .flatten()
            .filter(|entry| entry["level"] == "SEVERE")
            .map(|entry| entry["message"].as_str().unwrap_or_default().to_string())
            .collect()
    }

    pub async fn find(&self, css: &str) -> fantoccini::elements::Element {
        self.client
            .find(Locator::Css(css))
            .await
            .unwrap_or_else(|e| panic!("{css}: {e}"))
    }

    pub async fn click(&self, css: &str) {
        self.find(css)
            .await
            .click()
            .await
            .unwrap_or_else(|e| panic!("click {css}: {e}"));
    }

    pub async fn text(&self, css: &str) -> String {
        self.find(css).await.text().await.unwrap()
    }

    /// The value of a script run in the page, with `args` as its `arguments`.
    pub async fn eval(&self, script: &str, args: Vec<Value>) -> Value {
        self.client
            .execute(script, args)
            .await
            .unwrap_or_else(|e| panic!("script failed ({e}): {script}"))
    }

    /// Waits until `script` returns something truthy, and returns it.
    pub async fn wait_until(&self, what: &str, timeout: Duration, script: &str) -> Value {
        let deadline = Instant::now() + timeout;
        loop {
            let value = self.eval(script, vec![]).await;
            let truthy = match &value {
                Value::Null => false,
                Value::Bool(b) => *b,
                Value::String(s) => !s.is_empty(),
                Value::Number(n) => n.as_f64() != Some(0.0),
                _ => true,
            };
            if truthy {
                return value;
            }
            if Instant::now() > deadline {
                let errors = self.errors().await;
                panic!("waited {timeout:?} for {what}; browser errors: {errors:?}");
            }
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    }

    /// Limits the page's uploads to `bytes_per_second` (DevTools network emulation), or lifts
    /// the limit.
    pub async fn throttle_upload(&self, bytes_per_second: Option<u64>) {
        self.client
            .issue_cmd(NetworkConditions(bytes_per_second))
            .await
            .expect("network conditions");
    }

    /// Ends the session, which closes Chromium, then stops the driver.
    pub async fn close(mut self) {
        let client = self.client.clone();
        let _ = client.close().await;
        self.stop_driver();
    }

    fn stop_driver(&mut self) {
        let _ = Command::new("kill")
            .args(["-KILL", "--", &format!("-{}", self.driver.id())])
            .status();
        let _ = self.driver.wait();
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        if let Ok(None) = self.driver.try_wait() {
            self.stop_driver();
        }
    }
}

/// The URL of one of ChromeDriver's own commands of a session.
fn session_command(
    base_url: &url::Url,
    session_id: Option<&str>,
    command: &str,
) -> Result<url::Url, url::ParseError> {
    base_url.join(&format!(
        "session/{}/{command}",
        session_id.unwrap_or_default()
    ))
}

/// ChromeDriver's log command (`goog:loggingPrefs`), which the W3C protocol lacks.
#[derive(Debug)]
struct BrowserLog;

impl WebDriverCompatibleCommand for BrowserLog {
    fn endpoint(
        &self,
        base_url: &url::Url,
        session_id: Option<&str>,
    ) -> Result<url::Url, url::ParseError> {
        session_command(base_url, session_id, "se/log")
    }

    fn method_and_body(&self, _: &url::Url) -> (http::Method, Option<String>) {
        (
            http::Method::POST,
            Some(json!({ "type": "browser" }).to_string()),
        )
    }
}

/// The share of a PNG's pixels farther than `tolerance` (summed over the colour channels)
/// from `background`.
pub fn share_not_background(png: &[u8], background: [u8; 3], tolerance: u32) -> f64 {
    let image = image::load_from_memory(png)
        .expect("a PNG screenshot")
        .to_rgb8();
    let total = (image.width() * image.height()).max(1) as f64;
    let differing = image
        .pixels()
        .filter(|p| {
            (0..3)
                .map(|c| (p.0[c] as i32 - background[c] as i32).unsigned_abs())
                .sum::<u32>()
                > tolerance
        })
        .count();
    differing as f64 / total
}

/// ChromeDriver's network emulation: an upload limit, or none.
#[derive(Debug)]
struct NetworkConditions(Option<u64>);

impl WebDriverCompatibleCommand for NetworkConditions {
    fn endpoint(
        &self,
        base_url: &url::Url,
        session_id: Option<&str>,
    ) -> Result<url::Url, url::ParseError> {
        session_command(base_url, session_id, "chromium/network_conditions")
    }

    fn method_and_body(&self, _: &url::Url) -> (http::Method, Option<String>) {
        match self.0 {
            Some(upload) => (
                http::Method::POST,
                Some(
                    json!({ "network_conditions": {
                        "offline": false,
                        "latency": 0,
                        "download_throughput": 1u64 << 30,
                        "upload_throughput": upload,
                    }})
                    .to_string(),
                ),
            ),
            None => (http::Method::DELETE, None),
        }
    }
}
