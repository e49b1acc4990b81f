"""Who may write what: the Zenoh access-control list of a site, and user/password helpers.

The router enforces it (``python -m runtime.router --acl LOOPS --users FILE``, or
``zenohd`` with the same configuration; see deploy/zenoh/README.md).  Every service
connects to the router as a client that authenticates with a user name and a password
(``--user``/``--password`` or ``--auth-file``, :mod:`runtime.session`); the ACL matches
the user name.  Per loop ``L``:

===========  ==================================================================
identity     may write (everything else is denied: ``default_permission: deny``)
===========  ==================================================================
plant        put ``ddc/L/pv``, ``ddc/L/status/plant``; the ``ddc/L/plant/describe``
             queryable and its replies; liveliness ``ddc/L/alive/plant``
controller   put ``ddc/L/mv``, ``model``, ``event``, ``fit``, ``status/controller``;
             liveliness ``ddc/L/alive/controller``
supervisor   put ``ddc/L/setpoint``, ``status/supervisor``; the
             ``ddc/L/supervisor/request`` queryable and its replies; liveliness
             ``ddc/L/alive/supervisor``
recorder     liveliness ``ddc/L/alive/recorder``
operator     query ``ddc/L/supervisor/request`` (the only way to ask for a set point)
===========  ==================================================================

Every identity of the site may read the loop: subscribe under ``ddc/L/**``, query
``ddc/L/plant/describe``, watch liveliness.  Writes are filtered where they enter the
router (``ingress``): a denied put never leaves it, so no subscriber can see it.

With ``per_loop=True`` the plant, controller and supervisor of loop ``L`` are the users
``plant-L``, ``controller-L`` and ``supervisor-L`` (one plant cannot write another loop's
PV); the recorder and the operator stay site-wide.

Several meshed routers (``ddc up --routers N``) pass each other's traffic on: what one
router forwards entered it through its own ACL already.  A router is recognised by the
others (:func:`router_subjects`) as the user ``router`` when it dials them, by its Zenoh
id when they dial it (the dialling side learns no user name), and over TLS by its
certificate's common name ``router`` either way.
"""
from __future__ import annotations

import os

from schemas import keys

__all__ = ["ROLES", "LOOP_ROLES", "USRPWD", "username", "usernames", "check_loops",
           "acl_config", "parse_users", "read_users", "read_auth_file", "check_credential",
           "router_auth", "client_auth", "missing_users", "ROUTER", "router_subjects"]

ROLES = ("plant", "controller", "supervisor", "recorder", "operator")
#: Roles that are one process per loop, so can have one identity per loop.
LOOP_ROLES = ("plant", "controller", "supervisor")
#: The usrpwd section of a Zenoh configuration.
USRPWD = "transport/auth/usrpwd"

# What each role may send into the router for one loop: message type -> keys.
# Replies are allowed only on the queryable's own key: both queryables reply on it.
_WRITES = {
    "plant": {"put": (keys.pv, keys.plant_status),
              "declare_queryable": (keys.plant_describe,), "reply": (keys.plant_describe,),
              "liveliness_token": (lambda loop: keys.alive(loop, "plant"),)},
    "controller": {"put": (keys.mv, keys.model, keys.event, keys.fit, keys.controller_status),
                   "liveliness_token": (lambda loop: keys.alive(loop, "controller"),)},
    "supervisor": {"put": (keys.setpoint, keys.supervisor_status),
                   "declare_queryable": (keys.supervisor_request,),
                   "reply": (keys.supervisor_request,),
                   "liveliness_token": (lambda loop: keys.alive(loop, "supervisor"),)},
    "recorder": {"liveliness_token": (lambda loop: keys.alive(loop, "recorder"),)},
    "operator": {"query": (keys.supervisor_request,)},
}

# Reading, for every identity.  The router forwards to a client only what that client
# asked for (its subscribers, its queries), so allowing every egress message type is
# no more than "may read".  The router's own token lives under ddc/_site.
_SITE = keys.site_all()
_READ_EGRESS = ["put", "declare_subscriber", "declare_queryable", "query", "reply",
                "liveliness_token"]
_READ_INGRESS = ["declare_subscriber", "liveliness_query", "declare_liveliness_subscriber"]
#: The user name (and certificate common name) of a site's routers among themselves.
ROUTER = "router"
# What a router relays for another, both ways: everything but deletes, which no
# identity may send into any router.
_RELAY = ["put", "declare_subscriber", "declare_queryable", "query", "reply",
          "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"]


def username(role: str, loop: str | None = None, per_loop: bool = False) -> str:
    """The user name of ``role`` (for ``loop`` when ``per_loop`` and it is a loop role)."""
    if role not in ROLES:
        raise ValueError(f"unknown role {role!r}: one of {', '.join(ROLES)}")
    if per_loop and role in LOOP_ROLES:
        if loop is None:
            raise ValueError(f"per-loop identities need the loop of {role!r}")
        return f"{role}-{keys.check_loop(loop)}"
    return role


def usernames(loops, per_loop: bool = False) -> list[str]:
    """Every user name the ACL of ``loops`` names, in :data:`ROLES` order."""
    names = [username(role, loop, per_loop) for role in ROLES for loop in loops]
    return list(dict.fromkeys(names))


def check_loops(loops) -> list[str]:
    """``loops`` as a list if every name is valid and none repeats, else ValueError."""
    loops = [keys.check_loop(loop) for loop in loops]
    if not loops:
        raise ValueError("the ACL needs at least one loop")
    if len(set(loops)) != len(loops):
        raise ValueError(f"a loop is named twice: {', '.join(loops)}")
    return loops


def acl_config(loops, per_loop: bool = False, routers: list[dict] | None = None) -> dict:
    """The ``access_control`` section of the router's Zenoh configuration for ``loops``.

    Parameters
    ----------
    loops : iterable of str
        Loop names (:func:`schemas.keys.check_loop`).
    per_loop : bool
        One identity per loop for the plant, controller and supervisor (see the module).
    routers : list of dict, optional
        How the site's other routers are recognised (:func:`router_subjects`): each may
        relay every message type but deletes, both ways, on the site's keys.  None: a
        router of its own.

    Returns
    -------
    dict
        JSON-ready: ``{"enabled": True, "default_permission": "deny", "rules": [...],
        "subjects": [...], "policies": [...]}``.
    """
    loops = check_loops(loops)
    trees = [keys.loop_all(loop) for loop in loops] + [_SITE]
    rules = [
        {"id": "read-out", "permission": "allow", "flows": ["egress"],
         "messages": _READ_EGRESS, "key_exprs": trees},
        {"id": "read-in", "permission": "allow", "flows": ["ingress"],
         "messages": _READ_INGRESS, "key_exprs": trees},
        {"id": "describe", "permission": "allow", "flows": ["ingress"],
         "messages": ["query"], "key_exprs": [keys.plant_describe(loop) for loop in loops]},
    ]
    everyone = usernames(loops, per_loop)
    subjects = [{"id": "site", "usernames": everyone}]
    policies = [{"id": "site", "rules": ["read-out", "read-in", "describe"],
                 "subjects": ["site"]}]
    # One subject per identity, and one rule per (identity, message type): a rule's
    # messages and key_exprs combine as a product, and the key sets differ by type.
    for user in everyone:
        role = user.split("-", 1)[0]
        mine = [loop for loop in loops if username(role, loop, per_loop) == user]
        ids = []
        for message, key_fns in _WRITES[role].items():
            ids.append(f"{user}/{message}")
            rules.append({"id": ids[-1], "permission": "allow", "flows": ["ingress"],
                          "messages": [message],
                          "key_exprs": [f(loop) for loop in mine for f in key_fns]})
        subjects.append({"id": user, "usernames": [user]})
        policies.append({"id": user, "rules": ids, "subjects": [user]})
    if routers:
        rules.append({"id": "router/relay", "permission": "allow",
                      "flows": ["ingress", "egress"], "messages": _RELAY, "key_exprs": trees})
        ids = [f"routers-{i}" for i in range(1, len(routers) + 1)]
        subjects += [{"id": i, **match} for i, match in zip(ids, routers)]
        policies.append({"id": "routers", "rules": ["router/relay"], "subjects": ids})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def router_subjects(tls: bool, dialled_ids=()) -> list[dict]:
    """ACL subjects that match the site's other routers (for :func:`acl_config`).

    Parameters
    ----------
    tls : bool
        The routers link over mutual TLS: a router is its certificate, common name
        :data:`ROUTER` (only the site's CA can sign one), whichever side dialled.
    dialled_ids : iterable of str
        Without TLS: the Zenoh ids of the routers this one dials.  A router that dials
        this one authenticates as the user :data:`ROUTER`; one this router dials proves
        nothing to it (usrpwd authenticates the dialling side only), so its id is all
        there is.  An id can be claimed by any client that holds a site credential
        while that router is down: across hosts, use TLS.
    """
    if tls:
        return [{"cert_common_names": [ROUTER]}]
    dialled = list(dialled_ids)
    return [{"usernames": [ROUTER]}] + ([{"zids": dialled}] if dialled else [])


# -- user/password ------------------------------------------------------------------------

def check_credential(user: str, password: str) -> tuple[str, str]:
    """``(user, password)`` if Zenoh's dictionary format can hold them, else ValueError.

    Zenoh reads ``user:password`` per line, splits at the first ``:`` and trims both
    sides, so a user name must not contain ``:`` and neither may have surrounding
    blanks or line breaks.
    """
    for what, v in (("user", user), ("password", password)):
        if not isinstance(v, str) or not v:
            raise ValueError(f"the zenoh {what} must be a non-empty string")
        if v != v.strip() or "\n" in v or "\r" in v:
            raise ValueError(f"the zenoh {what} must not have surrounding blanks or line breaks")
    if ":" in user:
        raise ValueError(f"the zenoh user {user!r} must not contain ':'")
    return user, password


def parse_users(text: str, where: str = "users file") -> dict[str, str]:
    """``{user: password}`` from a usrpwd dictionary, read exactly as Zenoh reads it.

    One ``user:password`` per line; blank lines are skipped.  There are no comments:
    Zenoh refuses a line without ``:`` and would take ``#user:pw`` as the user ``#user``.
    """
    users = {}
    for n, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line:
            continue
        user, sep, password = line.partition(":")
        user, password = user.strip(), password.strip()
        if not sep or not user or not password:
            raise ValueError(f"{where} line {n}: expected user:password (no comments)")
        if user in users:
            raise ValueError(f"{where} line {n}: user {user!r} given twice")
        users[user] = password
    return users


def read_users(path: str) -> dict[str, str]:
    """:func:`parse_users` of the file ``path`` (ValueError if unreadable or malformed)."""
    try:
        with open(path, encoding="utf-8") as f:
            return parse_users(f.read(), path)
    except OSError as e:
        raise ValueError(f"cannot read {path}: {e.strerror or e}") from None


def read_auth_file(path: str) -> tuple[str, str]:
    """The one ``user:password`` of a service's credentials file (ValueError if not)."""
    users = read_users(path)
    if len(users) != 1:
        raise ValueError(f"{path}: expected one user:password line, found {len(users)}")
    return check_credential(*next(iter(users.items())))


def router_auth(dictionary_file: str) -> dict:
    """Configuration ``{path: value}`` that makes a router accept only these users.

    The path is made absolute: zenohd and a service may not share a working directory.
    """
    return {f"{USRPWD}/dictionary_file": os.path.abspath(dictionary_file)}


def client_auth(user: str, password: str) -> dict:
    """Configuration ``{path: value}`` that authenticates a session as ``user``."""
    user, password = check_credential(user, password)
    return {f"{USRPWD}/user": user, f"{USRPWD}/password": password}


def missing_users(users, loops, per_loop: bool = False) -> list[str]:
    """Identities the ACL of ``loops`` names that the dictionary ``users`` lacks."""
    return [u for u in usernames(check_loops(loops), per_loop) if u not in users]
