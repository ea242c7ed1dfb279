"""Learning the navigation policy: V-RACER with ReF-ER (``vracer``), its network (``network``), its hyper-parameters
(``config``) and the learned-policy file format and loader (``policy``); the training command ``abf-train`` drives
them from the application layer (``abf_app.train``)."""
