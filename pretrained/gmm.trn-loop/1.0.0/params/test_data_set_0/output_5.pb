B
backgroundJ В*~:~m╚9r%ю: зя9QT:▄л╒9К╪п:ъ╨o9