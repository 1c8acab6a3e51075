"""Per-run credentials, the router's access control list and optional TLS (issue 7).

The launcher writes, into ``<out>/zenoh/`` (mode 0700, files 0600):

* ``passwords.txt``: the router's usrpwd dictionary, one ``user:password`` line per node
  (fresh random passwords every run);
* ``router.json5``: the router's config: usrpwd authentication against that dictionary and an
  ACL with ``default_permission: deny``;
* ``<node>.json5``: one client config per node with its own user and password.

Users: ``robot-<i>``, ``base-0``, ``target-0``, ``launcher`` (the recorder and fault injector),
``operator`` (``python -m orchestration.faults`` against a running cluster) and ``viewer``
(``python -m orchestration.viewer live``, read-only). The ACL lets every
team member read the run's keys and follow liveliness; it lets each one *publish* only its own:

=============  ===========================================================================
user           may put on (ingress)
=============  ===========================================================================
robot-i        ``link/i/*``, ``robot/i/heartbeat``, ``shell/stats/robot/i``; token ``alive/robot/i``;
               answers queries on ``robot/i/plan``; asks ``plan``
base-0         ``plan``, ``bs/**``, ``shell/stats/base/0``; token ``alive/base/0``; answers ``plan``;
               asks ``robot/*/plan``
target-0       ``target/**``, ``ctl`` (its 'end'), ``shell/stats/target/0``; token ``alive/target/0``
launcher       ``ctl`` ('go', 'deteriorate'), ``shell`` ('report', 'exit'), ``fault/link`` (link
               faults), ``faultlog`` (answers to the fault command line); token ``alive/launcher/*``
operator       ``faultreq`` only
viewer         nothing (issue 17: it reads everything); token ``viewer/up``; asks ``plan``
=============  ===========================================================================

Neither the launcher nor the operator may put on ``plan`` or a link key (issue 14). What the
launcher injects on the team's keys (``garbage``, ``fuzz``) it puts with the credentials of the
key's owner (:func:`owner_of`), as a member with a bug would; the ``rogue`` fault opens a
session as a robot. Plans are signed as well (``common.wire.signing``), so a forged plan put with
the base station's own zenoh user is still dropped by the robots.

A session without a valid user and password is refused when it opens; a member's put on a key
it does not own is dropped by the router and never reaches a subscriber.

TLS (optional, for running across hosts): :func:`make_tls` writes a throwaway CA and a router
certificate with the ``cryptography`` package if it is installed, else with the ``openssl``
command line; :func:`tls_available` says whether either exists.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

from common.wire.keys import Keys

READ_MESSAGES = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"]
DELIVER_MESSAGES = ["put", "delete", "liveliness_token", "query", "reply", "declare_subscriber",
                    "declare_queryable", "declare_liveliness_subscriber", "liveliness_query"]


@dataclass
class Credentials:
    folder: Path
    router_config: Path
    node_configs: dict[str, Path] = field(default_factory=dict)  # node name (robot/3, launcher, ...) -> config
    users: dict[str, str] = field(default_factory=dict)  # node name -> user
    tls: bool = False

    def to_dict(self) -> dict:
        return {"folder": str(self.folder), "router_config": str(self.router_config), "tls": self.tls,
                "node_configs": {k: str(v) for k, v in self.node_configs.items()}, "users": dict(self.users)}


def user_of(name: str) -> str:
    """``robot/3`` -> ``robot-3``; ``launcher`` and ``operator`` stay."""
    return name.replace("/", "-")


def acl(prefix: str, n: int) -> dict:
    """The router's access control (zenoh 1.x ``access_control`` section): default deny. Every
    key expression comes from :class:`common.wire.keys.Keys`."""
    k = Keys(prefix)
    team = [user_of(x) for x in ["target/0", "base/0", "launcher", "viewer", *[f"robot/{i}" for i in range(n)]]]
    rules = [
        {"id": "read", "permission": "allow", "flows": ["ingress"], "messages": READ_MESSAGES,
         "key_exprs": [k.everything]},
        {"id": "deliver", "permission": "allow", "flows": ["egress"], "messages": DELIVER_MESSAGES,
         "key_exprs": [k.everything]},
    ]
    subjects = [{"id": "team", "usernames": team}]
    policies = [{"rules": ["read", "deliver"], "subjects": ["team"]}]

    def member(user: str, puts: list[str], token: str | None, serves: list[str] = (), asks: list[str] = ()) -> None:
        rid = f"own-{user}"
        rules.append({"id": rid + "-put", "permission": "allow", "flows": ["ingress"], "messages": ["put"],
                      "key_exprs": list(puts)})
        ids = [rid + "-put"]
        if token:
            rules.append({"id": rid + "-token", "permission": "allow", "flows": ["ingress"],
                          "messages": ["liveliness_token"], "key_exprs": [token]})
            ids.append(rid + "-token")
        if serves:
            rules.append({"id": rid + "-serve", "permission": "allow", "flows": ["ingress"],
                          "messages": ["declare_queryable", "reply"], "key_exprs": list(serves)})
            ids.append(rid + "-serve")
        if asks:
            rules.append({"id": rid + "-ask", "permission": "allow", "flows": ["ingress"], "messages": ["query"],
                          "key_exprs": list(asks)})
            ids.append(rid + "-ask")
        subjects.append({"id": user, "usernames": [user]})
        policies.append({"rules": ids, "subjects": [user]})

    for i in range(n):
        member(f"robot-{i}", [k.links_from(i), k.heartbeat(i), k.stats("robot", i)], k.alive("robot", i),
               serves=[k.robot_plan(i)], asks=[k.plan])
    member("base-0", [k.plan, k.all_base_station, k.stats("base", 0)], k.alive("base", 0), serves=[k.plan],
           asks=[k.all_robot_plans])
    member("target-0", [k.all_target, k.control, k.stats("target", 0)], k.alive("target", 0))
    member("launcher", [k.control, k.shell, k.fault_link, k.fault_log], k.all_launchers)
    rules.append({"id": "operator-put", "permission": "allow", "flows": ["ingress"], "messages": ["put"],
                  "key_exprs": [k.fault_request]})
    rules.append({"id": "operator-read", "permission": "allow", "flows": ["ingress"], "messages": READ_MESSAGES,
                  "key_exprs": [k.fault_log]})
    rules.append({"id": "operator-deliver", "permission": "allow", "flows": ["egress"], "messages": ["put"],
                  "key_exprs": [k.fault_log]})
    # the launcher's subscriber on the requests' key, made known to the operator's session: a
    # client's publisher that never learns of a subscriber stops sending once its interest is
    # answered (zenoh's write-side filtering), so without it a request put a little late was lost
    rules.append({"id": "operator-see", "permission": "allow", "flows": ["egress"], "messages": ["declare_subscriber"],
                  "key_exprs": [k.fault_request]})
    subjects.append({"id": "operator", "usernames": ["operator"]})
    policies.append({"rules": ["operator-put", "operator-read", "operator-deliver", "operator-see"],
                     "subjects": ["operator"]})
    # the viewer (issue 17) reads as the team does (the "team" subject) and puts nothing: only its
    # token, which no team member follows, and the late joiner's question for the plan in force
    rules.append({"id": "viewer-token", "permission": "allow", "flows": ["ingress"], "messages": ["liveliness_token"],
                  "key_exprs": [k.viewer_up]})
    rules.append({"id": "viewer-ask", "permission": "allow", "flows": ["ingress"], "messages": ["query"],
                  "key_exprs": [k.plan]})
    subjects.append({"id": "viewer", "usernames": ["viewer"]})
    policies.append({"rules": ["viewer-token", "viewer-ask"], "subjects": ["viewer"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def owner_of(prefix: str, key: str) -> str:
    """The node whose credentials may put on ``key`` in :func:`acl` (``robot/3``, ``base/0``,
    ``target/0``), or ``launcher`` for the launcher's keys and any other (:meth:`Keys.owner_of`)."""
    return Keys(prefix).owner_of(key)


def _write(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(text)


def make_credentials(out: Path, prefix: str, n: int, tls: TlsFiles | None = None) -> Credentials:
    """Fresh users, passwords, router config with the ACL, and one client config per node."""
    folder = Path(out) / "zenoh"
    folder.mkdir(parents=True, exist_ok=True)
    os.chmod(folder, 0o700)
    names = ["target/0", "base/0", *[f"robot/{i}" for i in range(n)], "launcher", "operator", "viewer"]
    passwords = {name: secrets.token_urlsafe(18) for name in names}
    dict_file = folder / "passwords.txt"
    _write(dict_file, "".join(f"{user_of(name)}:{pw}\n" for name, pw in passwords.items()))
    router_pw = secrets.token_urlsafe(18)
    router: dict = {"transport": {"auth": {"usrpwd": {"user": "router", "password": router_pw,
                                                      "dictionary_file": str(dict_file.resolve())}}},
                    "access_control": acl(prefix, n)}
    if tls is not None:
        router["transport"]["link"] = {"tls": {"root_ca_certificate": str(tls.ca), "listen_certificate": str(tls.cert),
                                               "listen_private_key": str(tls.key)}}
    router_config = folder / "router.json5"
    _write(router_config, json.dumps(router, indent=1))
    creds = Credentials(folder, router_config, tls=tls is not None)
    for name, pw in passwords.items():
        conf: dict = {"transport": {"auth": {"usrpwd": {"user": user_of(name), "password": pw}}}}
        if tls is not None:
            conf["transport"]["link"] = {"tls": {"root_ca_certificate": str(tls.ca)}}
        path = folder / f"{user_of(name)}.json5"
        _write(path, json.dumps(conf, indent=1))
        creds.node_configs[name] = path
        creds.users[name] = user_of(name)
    return creds


# --- TLS ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TlsFiles:
    ca: Path
    cert: Path
    key: Path


def tls_available() -> str | None:
    """'cryptography' or 'openssl' when a throwaway CA can be made here, else None."""
    try:
        import cryptography  # noqa: F401

        return "cryptography"
    except ImportError:
        pass
    return "openssl" if shutil.which("openssl") else None


def make_tls(folder: Path, hostnames: tuple[str, ...] = ("localhost",),
             ips: tuple[str, ...] = ("127.0.0.1",)) -> TlsFiles:
    """A throwaway CA and a router certificate signed by it (valid 2 days)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    files = TlsFiles(folder / "ca.pem", folder / "router.pem", folder / "router-key.pem")
    how = tls_available()
    if how == "cryptography":
        _tls_cryptography(files, hostnames, ips)
    elif how == "openssl":
        _tls_openssl(files, hostnames, ips)
    else:
        raise RuntimeError("TLS needs the 'cryptography' package or the openssl command line")
    return files


def _tls_cryptography(files: TlsFiles, hostnames, ips) -> None:
    import datetime
    import ipaddress

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    now = datetime.datetime.now(datetime.UTC)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "resilient-tracking throwaway CA")])
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(minutes=5))
          .not_valid_after(now + datetime.timedelta(days=2))
          .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
          .sign(ca_key, hashes.SHA256()))
    key = ec.generate_private_key(ec.SECP256R1())
    san = [x509.DNSName(h) for h in hostnames] + [x509.IPAddress(ipaddress.ip_address(i)) for i in ips]
    cert = (x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, hostnames[0])]))
            .issuer_name(ca_name).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=2))
            .add_extension(x509.SubjectAlternativeName(san), critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .sign(ca_key, hashes.SHA256()))
    files.ca.write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    files.cert.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    _write(files.key, key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                        serialization.NoEncryption()).decode())


def _tls_openssl(files: TlsFiles, hostnames, ips) -> None:
    d = files.ca.parent
    ca_key = d / "ca-key.pem"
    san = ",".join([f"DNS:{h}" for h in hostnames] + [f"IP:{i}" for i in ips])
    ext = d / "san.ext"
    ext.write_text(f"subjectAltName={san}\nbasicConstraints=CA:FALSE\n")

    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], check=True, capture_output=True)

    run("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-days", "2",
        "-subj", "/CN=resilient-tracking throwaway CA", "-keyout", str(ca_key), "-out", str(files.ca))
    csr = d / "router.csr"
    run("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-subj",
        f"/CN={hostnames[0]}", "-keyout", str(files.key), "-out", str(csr))
    run("x509", "-req", "-in", str(csr), "-CA", str(files.ca), "-CAkey", str(ca_key), "-CAcreateserial",
        "-days", "2", "-extfile", str(ext), "-out", str(files.cert))
    os.chmod(files.key, 0o600)
