# /main.py on the glove: config -> hardware -> link -> App (boot self-test, loop).
# It stays source (the board runs main.py by name); the firmware itself is the
# precompiled /lib/glovefw.
#
# Never a boot loop: a saved config that makes start-up raise, or that two
# boots in a row did not survive for a few seconds (a reset or a hang in
# between), is set aside as /config.json.bad; the glove then starts on its
# defaults with the Hall calibration kept and says so in LOG frames.


def main(path="/config.json", board=None, link=None, run=True):
    from glovefw.app import App
    from glovefw.config import Config

    if board is None:
        from glovefw import board
    if board.boot_button_held():
        print("glovefw: BOOT held at start-up, staying in the REPL")
        return None
    cfg = Config(path)
    cfg.load()
    cfg.boot_begin()
    if link is None:
        from glovefw.link import stdio_link

        link = stdio_link()
    try:
        app = App(board.build(cfg.data), link, cfg)
    except Exception as e:
        if not cfg.from_file:
            raise  # DEFAULTS themselves fail: a firmware bug, let the REPL show it
        cfg.set_aside("start-up failed: %s: %s" % (type(e).__name__, e))
        app = App(board.build(cfg.data), link, cfg)
    app.boot()
    if run:
        app.run()
    return app


if __name__ == "__main__":
    main()
