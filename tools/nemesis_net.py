"""Network hosts for the nemesis (tools/nemesis.py --partitions): network namespaces on one
bridge, as launch/netns.sh builds them, and a partition of one host (its link taken down, then
up again: the kernel drops what either side sends meanwhile, TCP retransmits after).

Needs root and iproute2 (`ip`). Host 0 holds the env-server (the router) and a served model;
hosts 1..K the agent processes.
"""

import subprocess


def ip(*args, check=True):
    r = subprocess.run(["ip", *args], capture_output=True, text=True)
    if check and r.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {r.stderr.strip()}")


class Hosts:
    def __init__(self, tag, count, net):
        self.tag, self.count, self.net = tag, count, net
        self.bridge = f"br{tag}"
        self.close()  # what an interrupted trial of the same tag left
        ip("link", "add", self.bridge, "type", "bridge")
        ip("link", "set", self.bridge, "up")
        for h in range(count + 1):
            ns = self.namespace(h)
            ip("netns", "add", ns)
            ip("link", "add", self.link(h), "type", "veth", "peer", "name", f"p{self.tag}{h}")
            ip("link", "set", self.link(h), "master", self.bridge, "up")
            ip("link", "set", f"p{self.tag}{h}", "netns", ns)
            ip("-n", ns, "link", "set", "lo", "up")
            ip("-n", ns, "link", "set", f"p{self.tag}{h}", "name", "eth0")
            ip("-n", ns, "addr", "add", f"{self.address(h)}/24", "dev", "eth0")
            ip("-n", ns, "link", "set", "eth0", "up")

    def namespace(self, h):
        return f"{self.tag}-h{h}"

    def link(self, h):
        """The bridge's end of host h's cable."""
        return f"v{self.tag}{h}"

    def address(self, h):
        return f"10.232.{self.net}.{h + 1}"

    def prefix(self, h):
        """What runs a command on host h."""
        return ["ip", "netns", "exec", self.namespace(h)]

    def cut(self, h):
        ip("link", "set", self.link(h), "down")

    def heal(self, h):
        ip("link", "set", self.link(h), "up")

    def close(self):
        for h in range(self.count + 1):
            ip("netns", "del", self.namespace(h), check=False)
            ip("link", "del", self.link(h), check=False)
        ip("link", "del", self.bridge, check=False)
