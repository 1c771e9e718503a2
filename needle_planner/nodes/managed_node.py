"""A scene node with a lifecycle, as Nav2's servers are: configure loads, activate serves.

``configure`` runs the node's scene start-up (load the scene, build and warm its models; a
failure is FAILURE, and the reason stays as SCENE_ERROR), ``activate``/``deactivate`` switch
serving on and off, ``cleanup`` drops the scene. With the ``autostart`` parameter (default
true) the node configures and activates itself before it spins, so ``ros2 run`` just works; a
lifecycle manager (or ``ros2 lifecycle set``) drives it when ``autostart`` is false.
"""

from __future__ import annotations

from typing import Any

from rclpy.lifecycle import LifecycleNodeMixin, LifecycleState, TransitionCallbackReturn

from needle_planner.nodes.scene_node import SceneNode, bool_param


class ManagedSceneNode(LifecycleNodeMixin, SceneNode):
    """Base of a managed node; ``STARTUP_PARAMETERS`` are checked at each ``configure``."""

    STARTUP_PARAMETERS: tuple[str, ...] = ()

    def __init__(self, node_name: str, **kwargs: Any) -> None:
        SceneNode.__init__(self, node_name, **kwargs)
        LifecycleNodeMixin.__init__(self)
        self.active = False
        self.declare_parameter("autostart", True,
                               bool_param("configure and activate at start-up", read_only=True))

    def autostart(self) -> None:
        """Configure and activate now when the ``autostart`` parameter says so.

        Call it before creating the endpoints (they appear once the node can serve) and
        :meth:`announce_ready` after them: the "ready" line means every endpoint exists.
        """
        self._announce_on_activate = False
        try:
            if self.get_parameter("autostart").value and (
                    self.trigger_configure() == TransitionCallbackReturn.SUCCESS):
                self.trigger_activate()
        finally:
            self._announce_on_activate = True

    def announce_ready(self) -> None:
        """Log the node's "ready" line for its state after start-up."""
        if self.active:
            self.get_logger().info(f"{self.get_name()} ready (active)")
        elif self._scene_error is not None:
            self.get_logger().info(
                f"{self.get_name()} ready: configure failed, every request is answered with "
                "SCENE_ERROR")
        else:
            self.get_logger().info(
                f"{self.get_name()} ready (unconfigured: configure, then activate)")

    def not_ready_reason(self) -> str | None:
        """Why requests cannot be served now (None: active)."""
        if self.active:
            return None
        return f"{self.get_name()} is not active (lifecycle: configure, then activate)"

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Load the scene and build its models (FAILURE keeps the reason as SCENE_ERROR)."""
        self._start_scene(self.STARTUP_PARAMETERS)
        ok = self._scene_error is None
        return TransitionCallbackReturn.SUCCESS if ok else TransitionCallbackReturn.FAILURE

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Serve requests."""
        self.active = True
        if getattr(self, "_announce_on_activate", True):  # a later (manual) activation
            self.get_logger().info(f"{self.get_name()} ready (active)")
        return super().on_activate(state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Answer NOT_READY again (work already queued still finishes)."""
        self.active = False
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Drop the scene and its models."""
        self._scene = None
        return TransitionCallbackReturn.SUCCESS
