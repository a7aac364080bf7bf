#!/bin/sh
# Redis for the topology: its configuration and ACL written at start, into a tmpfs, from the
# Docker secrets, so that no password is on a command line, in the environment or in an image.
#   user hynn     the service: keys under hynn:* only, and only the commands the service sends
#   user admin    operators and the drills (docker compose exec): everything
#   user default  no password at all (not even nopass): no client can log in as it
# The users hold SHA-256 digests, not the passwords. Every argument goes on to redis-server
# after the file: the compose file's `command:` sets persistence and the memory limit there.
set -eu
umask 077
conf=/run/hynn-redis # a tmpfs: the root file system is read-only

digest() {
    printf '%s' "$(cat "$1")" | sha256sum | cut -d' ' -f1
}

# Strings, hashes, sorted sets, key expiry, WATCH/MULTI/EXEC, Lua (EVAL/EVALSHA with SCRIPT LOAD
# and EXISTS, which redis-py's Script sends), PING. A command outside the list answers NOPERM
# (tests/test_docker.py checks that the list covers every command service/ sends).
service_commands="+get +set +getex +getdel +mget +del +unlink +exists +incr +incrby +decr +decrby
+hget +hmget +hset +hdel +hincrby +hexists +hlen
+expire +pexpire +pexpireat +ttl +pttl +persist +type
+zadd +zrem +zscore +zmscore +zcard +zcount +zincrby +zrange +zrevrange +zrangebyscore
+zrevrangebyscore +zremrangebyscore +zremrangebyrank +zpopmin +zpopmax +zrank +zinter
+watch +unwatch +multi +exec +discard
+eval +evalsha +eval_ro +evalsha_ro +script|load +script|exists
+ping +echo +time"

mkdir -p "$conf"
{
    # Redis replays the append-only file's MULTI/EXEC blocks as the default user and checks
    # them against its ACL (Debian's 7.0 does): a restricted default user would drop every
    # transaction on restart. So it may do everything, and nobody can be it (no password;
    # without nopass, protected mode does not refuse the locators either).
    echo "user default on resetpass ~* &* +@all"
    # shellcheck disable=SC2086 # one command a word
    echo "user hynn on #$(digest /run/secrets/redis_password) resetkeys ~hynn:* resetchannels" \
        -@all $service_commands
    echo "user admin on #$(digest /run/secrets/redis_admin_password) ~* &* +@all"
} >"$conf/users.acl"
printf '%s\n' "bind 0.0.0.0" "port 6379" "protected-mode yes" "aclfile $conf/users.acl" \
    >"$conf/redis.conf"

exec redis-server "$conf/redis.conf" "$@"
