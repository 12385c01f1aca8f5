//! Separate hosts on one machine, for tests and benchmarks of the link: two network
//! namespaces joined by a veth pair (root, `ip` and `tc` from iproute2).

use std::process::Command;

/// Two hosts on this machine: network namespaces joined by a veth pair, each end with an
/// address of a private /24 that exists inside the two namespaces only. Made by `ip` (root, as
/// CI runs); removed when dropped, whatever happened (deleting a namespace deletes its end of
/// the pair, and with it the other end).
#[derive(Debug)]
pub struct TwoHosts {
    /// The namespaces: the recorder's host and the remote host.
    pub names: [String; 2],
    /// Their veth interfaces.
    pub links: [String; 2],
    /// Their addresses (no prefix length).
    pub addrs: [String; 2],
}

impl TwoHosts {
    /// Makes the namespaces `fxr<id>r` and `fxr<id>h` with veth `fxr<id>r0` / `fxr<id>h0`,
    /// addresses `10.213.<n>.1` and `.2` (`n` from the process id, so concurrent test binaries
    /// pick different ranges); panics with `ip`'s message when this machine cannot (not root,
    /// no iproute2).
    pub fn new() -> Self {
        let id = std::process::id() % 100_000;
        let n = std::process::id() % 250 + 1;
        let hosts = Self {
            names: [format!("fxr{id}r"), format!("fxr{id}h")],
            links: [format!("fxr{id}r0"), format!("fxr{id}h0")],
            addrs: [format!("10.213.{n}.1"), format!("10.213.{n}.2")],
        };
        // Leftovers of a killed run with the same id go first.
        hosts.remove();
        let ip = |args: &[&str]| {
            let out = Command::new("ip").args(args).output().unwrap_or_else(|e| {
                panic!("could not run ip {args:?} (iproute2 from .ci/setup): {e}")
            });
            assert!(
                out.status.success(),
                "ip {}: {} (multi-host tests need root and iproute2)",
                args.join(" "),
                String::from_utf8_lossy(&out.stderr).trim()
            );
        };
        for ns in &hosts.names {
            ip(&["netns", "add", ns]);
        }
        ip(&[
            "link",
            "add",
            &hosts.links[0],
            "type",
            "veth",
            "peer",
            "name",
            &hosts.links[1],
        ]);
        for i in 0..2 {
            let (ns, link, addr) = (&hosts.names[i], &hosts.links[i], &hosts.addrs[i]);
            ip(&["link", "set", link, "netns", ns]);
            ip(&["-n", ns, "addr", "add", &format!("{addr}/24"), "dev", link]);
            ip(&["-n", ns, "link", "set", link, "up"]);
            ip(&["-n", ns, "link", "set", "lo", "up"]);
        }
        hosts
    }

    /// `program` run inside namespace `i` (0: the recorder's host, 1: the remote host).
    pub fn command(&self, i: usize, program: impl AsRef<std::ffi::OsStr>) -> Command {
        let mut cmd = Command::new("ip");
        cmd.args(["netns", "exec", &self.names[i]]).arg(program);
        cmd
    }

    /// Takes namespace `i`'s end of the link down (`up = false`) or up again.
    pub fn set_link(&self, i: usize, up: bool) {
        let status = Command::new("ip")
            .args(["-n", &self.names[i], "link", "set", &self.links[i]])
            .arg(if up { "up" } else { "down" })
            .status()
            .expect("ip");
        assert!(status.success(), "ip link set {} failed", self.links[i]);
    }

    /// Shapes what namespace `i` sends over its link to `rate` (`tc` token bucket, e.g.
    /// `1gbit`), as a switch port of that speed would.
    pub fn shape(&self, i: usize, rate: &str) {
        let out = self
            .command(i, "tc")
            .args([
                "qdisc",
                "add",
                "dev",
                &self.links[i],
                "root",
                "tbf",
                "rate",
                rate,
            ])
            .args(["burst", "512kb", "latency", "100ms"])
            .output()
            .expect("tc (iproute2)");
        assert!(
            out.status.success(),
            "tc on {}: {}",
            self.links[i],
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }

    fn remove(&self) {
        for ns in &self.names {
            let _ = Command::new("ip")
                .args(["netns", "del", ns])
                .stderr(std::process::Stdio::null())
                .status();
        }
    }
}

impl Default for TwoHosts {
    fn default() -> Self {
        Self::new()
    }
}

impl Drop for TwoHosts {
    fn drop(&mut self) {
        self.remove();
    }
}
