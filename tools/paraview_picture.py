"""docs/paraview.png: a run's model.vtu in ParaView (pvbatch): the nodes coloured by |u|, cut by the axial plane
through the craniotomy's centre, seen from above the craniotomy. Run with ParaView's own Python, e.g. on Debian
(packages paraview, python3-paraview, xvfb) after `mtled demo --3d`:

    xvfb-run -a pvbatch3.11 tools/paraview_picture.py out/demo3d/model.vtu docs/paraview.png centre=-60,30,18
"""
import sys

from paraview.simple import (Clip, ColorBy, GetActiveViewOrCreate, GetColorTransferFunction, Render, SaveScreenshot,
                             Show, Threshold, XMLUnstructuredGridReader)

src, out = sys.argv[1], sys.argv[2]
centre = [float(v) for v in sys.argv[3].split("=", 1)[1].split(",")]  # the craniotomy's centre, world mm (pvbatch turns a leading - into --)
model = XMLUnstructuredGridReader(FileName=[src])
view = GetActiveViewOrCreate("RenderView")
view.ViewSize = [1200, 800]
view.OrientationAxesVisibility = 1

nodes = Threshold(Input=model, Scalars=["POINTS", "kind"], LowerThreshold=-0.5, UpperThreshold=0.5)  # kind 0: nodes
cut = Clip(Input=nodes, ClipType="Plane")
cut.ClipType.Origin = centre
cut.ClipType.Normal = [0.0, 0.0, 1.0]  # keep the part below the craniotomy's axial plane
shown = Show(cut, view)
shown.SetRepresentationType("Points")
shown.PointSize = 4
ColorBy(shown, ("POINTS", "displacement", "Magnitude"))
GetColorTransferFunction("displacement").ApplyPreset("Turbo", True)
shown.SetScalarBarVisibility(view, True)
view.ResetCamera()
cam = view.GetActiveCamera()
cam.SetFocalPoint(0.0, 0.0, centre[2])
cam.SetPosition(centre[0] * 3.0, centre[1] * 2.0, centre[2] + 260.0)  # above and to the side of the craniotomy
cam.SetViewUp(0.0, 1.0, 0.0)
view.ResetCamera()
Render(view)
SaveScreenshot(out, view, ImageResolution=[1200, 800])
print("wrote", out)
