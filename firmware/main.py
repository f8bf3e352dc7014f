import glovefw.app

glovefw.app.main()
