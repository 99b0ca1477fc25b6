//! `steermap view FILE...`: serves the browser viewer (built into `target/viewer` by
//! `scripts/build-viewer.sh`) on 127.0.0.1 with the given artifacts preloaded.
//!
//! A minimal std-only HTTP/1.0-style server (one thread per connection, `Connection: close`,
//! GET and HEAD only). It serves the viewer's flat directory, `/preload.json` (the list of the
//! preloaded files) and `/files/{i}/{name}` (the bytes of the i-th FILE, read on each request).
//! Files are not validated here: the page shows each file's validation result, including the
//! error of a malformed one. Only loopback is bound.

use std::fs;
use std::io::{BufRead, BufReader, Write};
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;

use steermap::Error;

/// What the server knows: the viewer directory and the preloaded files.
#[derive(Debug)]
struct Site {
    viewer: PathBuf,
    files: Vec<PathBuf>,
}

/// A response: status, content type, body.
#[derive(Debug, PartialEq)]
struct Response {
    status: u16,
    content_type: &'static str,
    body: Vec<u8>,
}

impl Response {
    fn not_found() -> Response {
        Response {
            status: 404,
            content_type: "text/plain; charset=utf-8",
            body: b"not found\n".to_vec(),
        }
    }
}

/// The viewer directory: `--viewer DIR`, else `$STEERMAP_VIEWER_DIR`, else `viewer/` next to
/// the directory of this executable (`target/release/steermap` → `target/viewer`), else
/// `./target/viewer`; the first one holding `index.html`.
fn find_viewer(explicit: Option<&Path>) -> Result<PathBuf, Error> {
    let mut candidates: Vec<PathBuf> = Vec::new();
    if let Some(p) = explicit {
        candidates.push(p.to_path_buf());
    } else {
        if let Some(p) = std::env::var_os("STEERMAP_VIEWER_DIR") {
            candidates.push(PathBuf::from(p));
        }
        if let Ok(exe) = std::env::current_exe() {
            if let Some(dir) = exe.parent().and_then(Path::parent) {
                candidates.push(dir.join("viewer"));
            }
        }
        candidates.push(PathBuf::from("target/viewer"));
    }
    candidates
        .iter()
        .find(|c| c.join("index.html").is_file())
        .cloned()
        .ok_or_else(|| {
            let tried: Vec<String> = candidates.iter().map(|c| c.display().to_string()).collect();
            Error::io(format!(
                "viewer not found (tried {}): build it with `bash scripts/build-viewer.sh` or pass --viewer DIR",
                tried.join(", ")
            ))
        })
}

fn content_type(name: &str) -> &'static str {
    match name.rsplit('.').next() {
        Some("html") => "text/html; charset=utf-8",
        Some("js" | "mjs") => "text/javascript; charset=utf-8",
        Some("css") => "text/css; charset=utf-8",
        Some("wasm") => "application/wasm",
        Some("json") => "application/json",
        Some("png") => "image/png",
        _ => "application/octet-stream",
    }
}

/// `%XX` decoding of a URL path segment (invalid escapes are kept as they are).
fn percent_decode(s: &str) -> String {
    let b = s.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        let hex = |c: u8| (c as char).to_digit(16);
        if b[i] == b'%' && i + 2 < b.len() {
            if let (Some(h), Some(l)) = (hex(b[i + 1]), hex(b[i + 2])) {
                out.push((h * 16 + l) as u8);
                i += 3;
                continue;
            }
        }
        out.push(b[i]);
        i += 1;
    }
    String::from_utf8_lossy(&out).into_owned()
}

/// `%`-encoding of a file name for a URL path segment.
fn percent_encode(s: &str) -> String {
    s.bytes()
        .map(|c| {
            if c.is_ascii_alphanumeric() || b"-._~".contains(&c) {
                (c as char).to_string()
            } else {
                format!("%{c:02X}")
            }
        })
        .collect()
}

fn file_name(p: &Path) -> String {
    p.file_name()
        .map_or_else(|| "artifact".into(), |n| n.to_string_lossy().into_owned())
}

/// The JSON list of preloaded file URLs (relative to the page).
fn preload_json(files: &[PathBuf]) -> String {
    let urls: Vec<serde_json::Value> = files
        .iter()
        .enumerate()
        .map(|(i, f)| format!("files/{i}/{}", percent_encode(&file_name(f))).into())
        .collect();
    serde_json::Value::Array(urls).to_string()
}

/// Routes one GET path (without query) to a response.
fn route(site: &Site, path: &str) -> Response {
    let ok = |content_type, body| Response {
        status: 200,
        content_type,
        body,
    };
    if path == "/preload.json" {
        return ok("application/json", preload_json(&site.files).into_bytes());
    }
    if let Some(rest) = path.strip_prefix("/files/") {
        let index = rest.split('/').next().and_then(|i| i.parse::<usize>().ok());
        return match index.and_then(|i| site.files.get(i)).map(fs::read) {
            Some(Ok(bytes)) => ok("application/octet-stream", bytes),
            _ => Response::not_found(),
        };
    }
    let name = match path {
        "/" => "index.html".to_string(),
        p => percent_decode(p.trim_start_matches('/')),
    };
    // The viewer directory is flat: plain names only, never a path out of it.
    if name.is_empty() || name.contains(['/', '\\']) || name.starts_with('.') {
        return Response::not_found();
    }
    match fs::read(site.viewer.join(&name)) {
        Ok(bytes) => ok(content_type(&name), bytes),
        Err(_) => Response::not_found(),
    }
}

fn handle(site: &Site, stream: TcpStream) -> std::io::Result<()> {
    let mut reader = BufReader::new(stream.try_clone()?);
    let mut line = String::new();
    reader.read_line(&mut line)?;
    // Drain the headers (bodies are not accepted).
    let mut header = String::new();
    while reader.read_line(&mut header)? > 2 {
        header.clear();
    }
    let mut parts = line.split_whitespace();
    let (method, target) = (parts.next().unwrap_or(""), parts.next().unwrap_or("/"));
    let path = target.split(['?', '#']).next().unwrap_or("/");
    let response = match method {
        "GET" | "HEAD" => route(site, path),
        _ => Response {
            status: 405,
            content_type: "text/plain; charset=utf-8",
            body: b"method not allowed\n".to_vec(),
        },
    };
    let reason = match response.status {
        200 => "OK",
        404 => "Not Found",
        _ => "Method Not Allowed",
    };
    let mut out = stream;
    write!(
        out,
        "HTTP/1.1 {} {reason}\r\nContent-Type: {}\r\nContent-Length: {}\r\nCache-Control: no-store\r\nConnection: close\r\n\r\n",
        response.status,
        response.content_type,
        response.body.len()
    )?;
    if method != "HEAD" {
        out.write_all(&response.body)?;
    }
    out.flush()
}

/// `view FILE... [--port P] [--viewer DIR]`: serves until interrupted.
pub fn run(files: &[PathBuf], port: u16, viewer: Option<&Path>) -> Result<ExitCode, Error> {
    for f in files {
        if !f.is_file() {
            return Err(Error::io(format!("{}: not a readable file", f.display())));
        }
    }
    let site = Arc::new(Site {
        viewer: find_viewer(viewer)?,
        files: files.to_vec(),
    });
    let listener = TcpListener::bind(("127.0.0.1", port))
        .map_err(|e| Error::io(format!("cannot listen on 127.0.0.1:{port}: {e}")))?;
    let addr = listener
        .local_addr()
        .map_err(|e| Error::io(format!("listener address: {e}")))?;
    println!(
        "steermap viewer: http://{addr}/  ({} file(s) preloaded; Ctrl-C stops)",
        files.len()
    );
    for stream in listener.incoming().flatten() {
        let site = Arc::clone(&site);
        std::thread::spawn(move || {
            // A client that goes away mid-response is not an error of the server.
            let _ = handle(&site, stream);
        });
    }
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]
    use super::*;
    use std::io::Read;

    /// A fresh site folder per test: tests run in parallel threads of one process, and each
    /// removes its folder at the end.
    fn site(test: &str) -> (Site, PathBuf) {
        let dir = std::env::temp_dir().join(format!("steermap-view-{test}-{}", std::process::id()));
        fs::create_dir_all(&dir).unwrap();
        fs::write(dir.join("index.html"), "<!doctype html>").unwrap();
        fs::write(dir.join("app.mjs"), "export {}").unwrap();
        let art = dir.join("my file.steer.safetensors");
        fs::write(&art, [1u8, 2, 3]).unwrap();
        (
            Site {
                viewer: dir.clone(),
                files: vec![art],
            },
            dir,
        )
    }

    #[test]
    fn routes() {
        let (site, dir) = site("routes");
        assert_eq!(route(&site, "/").body, b"<!doctype html>");
        let js = route(&site, "/app.mjs");
        assert_eq!(js.content_type, "text/javascript; charset=utf-8");
        assert_eq!(
            route(&site, "/preload.json").body,
            br#"["files/0/my%20file.steer.safetensors"]"#
        );
        assert_eq!(
            route(&site, "/files/0/my%20file.steer.safetensors").body,
            [1, 2, 3]
        );
        assert_eq!(route(&site, "/files/1/x").status, 404);
        for bad in [
            "/../etc/passwd",
            "/%2e%2e%2fetc",
            "/.hidden",
            "/a/b",
            "/missing.js",
        ] {
            assert_eq!(route(&site, bad).status, 404, "{bad}");
        }
        fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn serves_over_tcp() {
        let (site, dir) = site("tcp");
        let listener = TcpListener::bind(("127.0.0.1", 0)).unwrap();
        let addr = listener.local_addr().unwrap();
        let server = std::thread::spawn(move || {
            let (stream, _) = listener.accept().unwrap();
            handle(&site, stream).unwrap();
        });
        let mut c = TcpStream::connect(addr).unwrap();
        c.write_all(b"GET /preload.json?x=1 HTTP/1.1\r\nHost: x\r\n\r\n")
            .unwrap();
        let mut text = String::new();
        c.read_to_string(&mut text).unwrap();
        server.join().unwrap();
        assert!(text.starts_with("HTTP/1.1 200 OK\r\n"), "{text}");
        assert!(text.contains("Content-Type: application/json"));
        assert!(text.ends_with(r#"["files/0/my%20file.steer.safetensors"]"#));
        fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn percent_coding() {
        assert_eq!(percent_decode("a%20b%zz%4"), "a b%zz%4");
        assert_eq!(percent_encode("a b/é"), "a%20b%2F%C3%A9");
    }
}
