"""Pictures and widgets: 2D views and sliders, 3D scrubbers and live views, static stills, posters.

view2d (matplotlib 2D and its sliders), frames3d (the meshes 3D views show), scrub3d (the k3d time
scrubber), live3d (the live re-meshing view), stills3d (static matplotlib pictures of 3D shapes),
poster (the static picture a widget shows without a kernel).
"""
