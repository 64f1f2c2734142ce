"""Plain and managed (lifecycle) hosts for the nodes' behaviour.

A node's behaviour is a :class:`NodeLogic` with five steps: ``_declare`` (parameters),
``_configure`` (load the database and the network, create publishers and workers; raises
:class:`~fmap_vpr.errors.FmapVprError` on unusable settings), ``_activate`` (subscribe),
``_deactivate`` (unsubscribe) and ``_cleanup`` (stop workers, destroy what configure
made). :class:`PlainNode` runs the steps at construction; :class:`ManagedNode` maps them to
the lifecycle transitions, with lifecycle publishers that publish only while active.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, cast

from rclpy.lifecycle import LifecycleNode, LifecyclePublisher, State, TransitionCallbackReturn
from rclpy.node import Node
from rclpy.publisher import Publisher
from rclpy.qos import QoSProfile

from fmap_vpr.errors import FmapVprError

if TYPE_CHECKING:
    from rclpy.impl.rcutils_logger import RcutilsLogger

# The behaviour is written against rclpy's Node (its publishers, timers, logger); at run
# time it is mixed in front of a Node or a LifecycleNode.
if TYPE_CHECKING:
    _Base = Node
else:
    _Base = object


class NodeLogic(_Base):
    """A node's behaviour: the lifecycle steps and how it makes its output publishers."""

    _configured = False

    if TYPE_CHECKING:
        # rclpy's is untyped, and reached through this class untyped_calls_exclude misses it
        def get_logger(self) -> RcutilsLogger:
            """Return the node's logger."""

    def _declare(self) -> None:
        raise NotImplementedError

    def _configure(self) -> None:
        raise NotImplementedError

    def _activate(self) -> None:
        raise NotImplementedError

    def _deactivate(self) -> None:
        raise NotImplementedError

    def _cleanup(self) -> None:
        raise NotImplementedError

    def _publisher(self, msg_type: Any, topic: str, qos: QoSProfile) -> Publisher:
        """Create an output publisher (a lifecycle one in a managed node)."""
        raise NotImplementedError

    def _destroy_publisher(self, publisher: Publisher) -> None:
        """Destroy a publisher made by :meth:`_publisher`."""
        raise NotImplementedError


class PlainNode(NodeLogic, Node):
    """An rclpy node that declares, configures and activates itself at construction."""

    def __init__(self, node_name: str, **kwargs: Any) -> None:
        """Create the node; StartupError (an FmapVprError) when it cannot be configured."""
        super().__init__(node_name, **kwargs)
        self._declare()
        self._configure()
        self._activate()

    def _publisher(self, msg_type: Any, topic: str, qos: QoSProfile) -> Publisher:
        return self.create_publisher(msg_type, topic, qos)

    def _destroy_publisher(self, publisher: Publisher) -> None:
        self.destroy_publisher(publisher)

    def destroy_node(self) -> None:
        """Stop the workers and free everything, then destroy the node."""
        if self._configured:
            self._cleanup()
        super().destroy_node()


class ManagedNode(NodeLogic, LifecycleNode):
    """A lifecycle node: parameters at construction, the rest as transitions."""

    def __init__(self, node_name: str, **kwargs: Any) -> None:
        """Declare the parameters; configure/activate come as lifecycle transitions."""
        super().__init__(node_name, **kwargs)
        self._declare()

    def _publisher(self, msg_type: Any, topic: str, qos: QoSProfile) -> Publisher:
        publisher: Publisher = self.create_lifecycle_publisher(msg_type, topic, qos)
        return publisher

    def _destroy_publisher(self, publisher: Publisher) -> None:
        self.destroy_lifecycle_publisher(cast(LifecyclePublisher, publisher))

    def on_configure(self, state: State) -> TransitionCallbackReturn:
        """Load the database and the network; a failure leaves the node unconfigured."""
        try:
            self._configure()
        except FmapVprError as exc:
            self.get_logger().error(f'cannot configure: {exc}')
            if self._configured:
                self._cleanup()
            return TransitionCallbackReturn.FAILURE
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: State) -> TransitionCallbackReturn:
        """Enable the publishers, then subscribe."""
        result = super().on_activate(state)
        self._activate()
        return result

    def on_deactivate(self, state: State) -> TransitionCallbackReturn:
        """Unsubscribe and disable the publishers."""
        self._deactivate()
        return super().on_deactivate(state)

    def on_cleanup(self, state: State) -> TransitionCallbackReturn:
        """Free the database, the networks and the publishers."""
        self._cleanup()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: State) -> TransitionCallbackReturn:
        """Free everything."""
        if self._configured:
            self._cleanup()
        return TransitionCallbackReturn.SUCCESS

    def destroy_node(self) -> None:
        """Stop the workers, then destroy the node."""
        if self._configured:
            self._cleanup()
        super().destroy_node()
