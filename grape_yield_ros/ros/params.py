"""ROS parameters from the one schema (:mod:`grape_yield_ros.core.params`).

A node declares every parameter of the stages it runs, with the schema's type,
default, description and range (so ``ros2 param describe`` shows them), and refuses
a bad value at start or on change with the schema's own reason.
"""

from __future__ import annotations

from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult

from ..core.params import SECTIONS, ParameterError, PipelineParams, StageParams


def _descriptor(spec) -> ParameterDescriptor:
    d = ParameterDescriptor(description=spec.description + (f" [{spec.unit}]" if spec.unit else ""))
    if spec.choices is not None:
        d.additional_constraints = spec.allowed()
    elif spec.type is float and spec.lo is not None and spec.hi is not None:
        d.floating_point_range = [FloatingPointRange(from_value=float(spec.lo), to_value=float(spec.hi), step=0.0)]
    elif spec.type is int and spec.lo is not None and spec.hi is not None:
        d.integer_range = [IntegerRange(from_value=int(spec.lo), to_value=int(spec.hi), step=1)]
    return d


class NodeParams:
    """Declares the parameters of ``sections`` on ``node`` and keeps a validated PipelineParams.

    ``.params`` is always a valid :class:`PipelineParams`; a change that the schema
    refuses is rejected (the reason goes back to the caller of set_parameters) and
    logged. ``on_change`` (optional) is called with the new PipelineParams.
    """

    def __init__(self, node, sections: tuple[type[StageParams], ...] = SECTIONS, on_change=None):
        self.node = node
        self.on_change = on_change
        self.names = [spec.name for cls in sections for spec in cls.specs()]
        specs = {spec.name: spec for cls in sections for spec in cls.specs()}
        values = {}
        try:
            for name, spec in specs.items():
                try:
                    values[name] = node.declare_parameter(name, spec.default, _descriptor(spec)).value
                except (InvalidParameterValueException, InvalidParameterTypeException) as exc:
                    given = getattr(node, "_parameter_overrides", {}).get(name)
                    raise ParameterError(name, given.value if given is not None else exc, spec.allowed()) from None
            self.params = PipelineParams.from_flat(values)
        except ParameterError as exc:
            node.get_logger().fatal(str(exc))
            raise
        node.add_on_set_parameters_callback(self._on_set)

    def _on_set(self, parameters) -> SetParametersResult:
        changes = {p.name: p.value for p in parameters if p.name in self.names}
        if not changes:
            return SetParametersResult(successful=True)
        try:
            new = self.params.replace(**changes)
        except ParameterError as exc:
            self.node.get_logger().warning(f"refused: {exc}")
            return SetParametersResult(successful=False, reason=str(exc))
        self.params = new
        if self.on_change is not None:
            self.on_change(new)
        return SetParametersResult(successful=True)
