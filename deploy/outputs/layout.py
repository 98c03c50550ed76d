"""A Foxglove layout for a run's channels (`deploy.outputs.channels`): a 3D panel of the scene, the
tracks and the fleet's poses; plots of u against u_hat; a spike raster; the fault log.

Built with the Foxglove SDK's layout classes (``foxglove.layouts``, of the optional ``foxglove-sdk``
package); open it in Foxglove with Layouts > Import from file.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from deploy.outputs import channels as C


def layout_json(uav_ids: Iterable[int], plot_uavs: int = 2) -> str:
    """The layout as JSON text: plots and raster of the first ``plot_uavs`` UAVs."""
    import foxglove.layouts as fl

    ids = list(uav_ids)
    shown = ids[:plot_uavs]
    topics = {t: fl.BaseRendererSceneUpdateTopicSettings(visible=True) for t in (C.SCENE, C.TRACKS)}
    topics |= {t: fl.BaseRendererPosesTopicSettings(visible=True) for t in (C.FLEET_EDGE, C.FLEET_TWIN)}
    three_d = fl.ThreeDeePanel(title="fleet", config=fl.ThreeDeeConfig(follow_tf=C.FRAME, topics=topics))
    colors = [f"#{int(r * 255):02x}{int(g * 255):02x}{int(b * 255):02x}" for r, g, b, _ in C.UAV_RGBA]

    def control_plot(axis: str) -> fl.PlotPanel:
        series = []
        for i in shown:
            c = colors[(i - 1) % len(colors)]
            series.append(fl.PlotSeries(value=f"{C.uav_topic(i, 'control')}.u.{axis}", label=f"u{axis} UAV {i}",
                                        color=c))
            series.append(fl.PlotSeries(value=f"{C.uav_topic(i, 'control')}.u_hat.{axis}",
                                        label=f"u_hat{axis} UAV {i}", color=c, line_style="dashed"))
        return fl.PlotPanel(title=f"u vs u_hat ({axis})", config=fl.PlotConfig(paths=series))

    raster = fl.PlotPanel(title="spike raster", config=fl.PlotConfig(paths=[
        fl.PlotSeries(value=f"{C.uav_topic(i, 'spikes')}.neurons[:]", label=f"neurons UAV {i}",
                      color=colors[(i - 1) % len(colors)], show_line=False) for i in shown]))
    logs = fl.LogPanel(title="faults", config=fl.LogConfig(topic_to_render=C.FAULTS))
    right = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(content=control_plot("x")), fl.SplitItem(content=control_plot("y")),
        fl.SplitItem(content=raster), fl.SplitItem(proportion=0.6, content=logs)])
    layout = fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=three_d), fl.SplitItem(proportion=2, content=right)]))
    return layout.to_json()


def write_layout(path: Path, uav_ids: Iterable[int]) -> Path | None:
    """Write the layout file; None (nothing written) without the Foxglove SDK."""
    try:
        text = layout_json(uav_ids)
    except ImportError:
        return None
    path.write_text(text, encoding="utf-8")
    return path
