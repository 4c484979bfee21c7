"""The one wrapper around the ``foxglove`` SDK's WebSocket server (pinned foxglove-sdk 0.30).

Read-only by construction: the server is started with *no* capability (no
``clientPublish``, ``services``, ``parameters``, ``connectionGraph``, ``time``), no
services, no server listener and no supported client encodings, so a client can
subscribe to what is advertised and nothing else: it cannot publish into the suite, call
the admission service or change a parameter (it cannot bypass authorization). Bound to
``127.0.0.1`` unless told otherwise.

Channels carry ROS 2 messages exactly as the bags do: schema name ``pkg/msg/Type``,
schema encoding ``ros2msg`` with the text ``inv_bag.msg_schemas.schema_text`` builds (the
one the recorder writes), message encoding ``cdr``: the same layout opens the live view
and a recorded bag.
"""

from __future__ import annotations

__all__ = ['ViewServer', 'SCHEMA_ENCODING', 'MESSAGE_ENCODING']

SCHEMA_ENCODING = 'ros2msg'
MESSAGE_ENCODING = 'cdr'


class ViewServer:
    """A Foxglove WebSocket server with one channel per ROS topic.

    Parameters
    ----------
    host : str
        Address to bind (default ``127.0.0.1``: this host only).
    port : int
        TCP port; 0 picks a free one (see :attr:`port`).
    name : str
        Server name shown to clients.
    backlog : int
        Messages queued per client; a client further behind loses its oldest (the SDK's
        policy: the server never waits for a client). The SDK's own default is 1024, under
        a second of the suite's 1 kHz topics.
    """

    def __init__(self, *, host: str = '127.0.0.1', port: int = 8765, name: str = 'inv_view',
                 backlog: int = 10000) -> None:
        import foxglove
        self._fg = foxglove
        self._context = foxglove.Context()
        try:
            self._server = foxglove.start_server(
                name=name, host=host, port=int(port), capabilities=[], services=None,
                server_listener=None, supported_encodings=None, context=self._context,
                message_backlog_size=int(backlog))
        except Exception as exc:        # the SDK raises its own error types
            raise RuntimeError(f'cannot serve the live view on {host}:{port}: {exc}') from None
        self._channels = {}
        self.host = host

    @property
    def port(self) -> int:
        """The TCP port the server listens on."""
        return int(self._server.port)

    def add_ros_topic(self, topic: str, type_name: str, schema: str) -> None:
        """Advertise ``topic`` carrying CDR messages of ``type_name`` (``pkg/msg/Type``) with
        the ``ros2msg`` schema text ``schema``; idempotent."""
        if topic in self._channels:
            return
        sch = self._fg.Schema(name=type_name, encoding=SCHEMA_ENCODING, data=schema.encode('utf-8'))
        self._channels[topic] = self._fg.Channel(topic, schema=sch, message_encoding=MESSAGE_ENCODING,
                                                 context=self._context)

    def topics(self) -> list:
        """The advertised topics."""
        return list(self._channels)

    def log(self, topic: str, data: bytes, log_time_ns: int) -> None:
        """Send one CDR message on ``topic`` to the subscribed clients."""
        ch = self._channels.get(topic)
        if ch is not None:
            ch.log(bytes(data), log_time=int(log_time_ns))

    def stop(self) -> None:
        """Close every channel and stop the server (idempotent)."""
        for ch in self._channels.values():
            try:
                ch.close()
            except Exception:     # already closed
                pass
        self._channels = {}
        if self._server is not None:
            self._server.stop()
            self._server = None
