"""``bevgs view PATH``: a local web viewer of a reconstruction, a drive map or any 3DGS PLY."""

from __future__ import annotations

from ._types import arg_int

#: Most splats ``--max-gaussians`` may ask for.
MAX_GAUSSIANS_ARG = 100_000_000


def register(sub):
    p = sub.add_parser(
        "view", help="look at a reconstruction, a drive map or a 3DGS PLY in the browser (local web viewer)",
        description="Serve a local web viewer (viser; its client ships in the wheel, no network needed) of PATH: "
                    "a 'bevgs map' folder, a 'bevgs reconstruct' folder or any 3DGS .ply. It shows the Gaussians, "
                    "the elevation surface coloured by height, elevation, uncertainty or frame count, the camera "
                    "poses, and reads the elevation where you click. Serves on localhost only unless --host is "
                    "given.")
    p.add_argument("path", help="map folder, reconstruction folder or .ply")
    p.add_argument("--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1: this machine only; "
                                                       "0.0.0.0 for every interface)")
    p.add_argument("--port", type=arg_int(1, 65535), default=8080,
                   help="port, 1-65535 (default 8080); one in use is refused")
    p.add_argument("--max-gaussians", type=arg_int(1, MAX_GAUSSIANS_ARG), default=1_500_000,
                   help="most splats sent to the browser (every k-th is kept beyond it; default 1500000)")
    p.add_argument("--screenshot", metavar="PNG", help="open the page in headless chromium, save a screenshot and exit")
    p.set_defaults(func=run)


def run(args) -> int:
    import time

    from ..infer.viewer import load_scene
    from ..infer.viewer_server import scene_ready_js, serve

    scene = load_scene(args.path, args.max_gaussians)
    for note in scene.warnings:
        print(f"warning: {note}", flush=True)
    server = serve(scene, args.host, args.port)
    host = "localhost" if args.host in ("127.0.0.1", "localhost") else args.host
    url = f"http://{host}:{server.get_port()}"
    print(f"viewer of {scene.title}: {url}", flush=True)
    if args.screenshot:
        from ..infer.browser_check import screenshot

        try:
            _, ready = screenshot(f"http://127.0.0.1:{server.get_port()}", args.screenshot,
                                  ready_js=scene_ready_js(scene), wait_s=8.0)
        finally:
            server.stop()
        print(f"screenshot: {args.screenshot} (scene {'loaded' if ready else 'NOT loaded'})")
        return 0 if ready else 1
    print("Ctrl-C to stop")
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        server.stop()
    return 0
