# The run's configuration, mounted at /etc/crowdnav in every pod: deploy/cluster's router.toml,
# learner.toml and actor.toml verbatim (the router's Service is named crowdnav-router, the
# address they connect to). tests/e2e/cluster_netns.rs checks the copies match; after editing those
# files regenerate this one with
#   kubectl create configmap crowdnav-config -n crowdnav --from-file=deploy/cluster/router.toml \
#     --from-file=deploy/cluster/learner.toml --from-file=deploy/cluster/actor.toml --dry-run=client -o yaml
# CROWDNAV_HMAC_KEY, from the crowdnav-hmac Secret, takes the place of the hmac.key file they name.
apiVersion: v1
kind: ConfigMap
metadata:
  name: crowdnav-config
data:
  router.toml: |
    # crowdnav router: the one address every learner and actor of a multi-machine run connects to.
    #   crowdnav router --config /etc/crowdnav/router.toml
    # Only the [zenoh] section is read; its mode is always "router". `--listen` / `--connect` on the
    # command line override the lists below.

    [zenoh]
    listen = ["tcp/0.0.0.0:7447"]   # the only port the cluster needs open (clients dial out to it)
    connect = []                    # other routers, for a mesh of routers (e.g. one per site)
    multicast_scouting = false      # explicit endpoints only; nothing is discovered on the LAN
    # A zenoh JSON5 file for TLS and access control:
    # config_file = "/etc/crowdnav/zenoh/router-acl.json5"
  learner.toml: |
    # crowdnav learner of a multi-machine run: PPO on one machine, actors elsewhere, all connected to
    # `crowdnav router` as zenoh clients.
    #   crowdnav learner --config /etc/crowdnav/learner.toml --run-dir /var/lib/crowdnav/runs/cluster
    # Everything but [zenoh] must be identical in actor.toml (the network, the observation width and
    # the rollout length have to agree); tests/e2e/cluster_netns.rs checks that the two files do.

    [run]
    name = "cluster"          # zenoh keys crowdnav/cluster/...: one name per concurrent run
    seed = 425
    total_env_steps = 40_000_000
    network = "paper"         # the authors' widths; "fast" for CPU-only actors
    actors = 4                # actor processes in the whole cluster: the learner waits for all of them
    hmac_key_file = "/etc/crowdnav/hmac.key"   # shared secret: unsigned or forged rollouts are rejected
    integrity = "sha256"      # HMAC-SHA256 / SHA-256; "blake3" hashes ~10x faster where SHA-256 bounds ingest

    [env]
    prediction = "none"

    [env.reward]
    danger_penalty = "speed-independent"

    [actor]
    envs = 4                  # 4 actors x 4 envs x 30 steps = the paper's 480-sample update
    threads = 4
    connect_timeout_s = 600   # how long a new actor waits for its first weights

    [learner]
    checkpoint_every = 200
    max_policy_lag = 0        # sync mode (exact PPO); > 0 lets actors run ahead and ride out outages

    [ppo]
    steps = 30

    [zenoh]
    mode = "client"           # client: everything goes through the router; peer also works
    connect = ["tcp/crowdnav-router:7447"]
    multicast_scouting = false
    # TLS instead (the file holds the certificates):
    # connect = ["tls/crowdnav-router:7447"]
    # config_file = "/etc/crowdnav/zenoh/learner-tls.json5"
  actor.toml: |
    # crowdnav actor of a multi-machine run: environments + policy inference on one machine, rollouts
    # to the learner through `crowdnav router`.
    #   crowdnav actor --config /etc/crowdnav/actor.toml --actor-id HOST-0 --index 0
    # --index seeds the actor's envs and must differ between all actors of the run; --connect overrides
    # [zenoh].connect. Everything but [zenoh] must be identical in learner.toml.

    [run]
    name = "cluster"          # zenoh keys crowdnav/cluster/...: one name per concurrent run
    seed = 425
    total_env_steps = 40_000_000
    network = "paper"         # the authors' widths; "fast" for CPU-only actors
    actors = 4                # actor processes in the whole cluster: the learner waits for all of them
    hmac_key_file = "/etc/crowdnav/hmac.key"   # shared secret: unsigned or forged rollouts are rejected
    integrity = "sha256"      # HMAC-SHA256 / SHA-256; "blake3" hashes ~10x faster where SHA-256 bounds ingest

    [env]
    prediction = "none"

    [env.reward]
    danger_penalty = "speed-independent"

    [actor]
    envs = 4                  # 4 actors x 4 envs x 30 steps = the paper's 480-sample update
    threads = 4
    connect_timeout_s = 600   # how long a new actor waits for its first weights

    [learner]
    checkpoint_every = 200
    max_policy_lag = 0        # sync mode (exact PPO); > 0 lets actors run ahead and ride out outages

    [ppo]
    steps = 30

    [zenoh]
    mode = "client"           # client: everything goes through the router; peer also works
    connect = ["tcp/crowdnav-router:7447"]
    multicast_scouting = false
    # TLS instead (the file holds the certificates):
    # connect = ["tls/crowdnav-router:7447"]
    # config_file = "/etc/crowdnav/zenoh/actor-tls.json5"
